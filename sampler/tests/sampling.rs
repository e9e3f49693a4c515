//! Behaviour of `Sampler::sample_view` on synthetic label maps.
#![allow(clippy::unwrap_used)]

use samtm_sampler::{
    double_grid, ClassQuota, EmptyMaskRule, LabelMap, SampleError, SampleSummary, Sampler,
    SamplingConfig, Scratch, ViewRole, GRID_LABEL,
};

const W: usize = 40;
const H: usize = 30;

/// Gripper (1) top-left block, tool (2) a thin bar, cube (3) a small square.
fn scene() -> Vec<u8> {
    let mut m = vec![0u8; W * H];
    for y in 2..12 {
        for x in 3..15 {
            m[y * W + x] = 1;
        }
    }
    for y in 20..22 {
        for x in 5..35 {
            m[y * W + x] = 2;
        }
    }
    for y in 8..12 {
        for x in 30..34 {
            m[y * W + x] = 3;
        }
    }
    m
}

fn sample(cfg: &SamplingConfig, labels: &[u8], role: ViewRole, seed: u64) -> (Vec<f32>, Vec<u8>) {
    let s = Sampler::new(cfg.clone()).unwrap();
    let p = s.points_per_view();
    let mut xy = vec![0.0; 2 * p];
    let mut lab = vec![0; p];
    let map = LabelMap::new(labels, W, H).unwrap();
    s.sample_view(role, &map, seed, &mut Scratch::new(), &mut xy, &mut lab)
        .unwrap();
    (xy, lab)
}

fn pixel_of(x: f32, y: f32) -> (usize, usize) {
    ((x * W as f32) as usize, (y * H as f32) as usize)
}

#[test]
fn every_point_lies_in_its_class_mask_with_the_quotas() {
    let m = scene();
    let cfg = SamplingConfig::pull_cube_tool();
    for seed in 0..20 {
        let (xy, lab) = sample(&cfg, &m, ViewRole::External, seed);
        for (i, &l) in lab.iter().enumerate() {
            let (c, r) = pixel_of(xy[2 * i], xy[2 * i + 1]);
            assert_eq!(m[r * W + c], l, "point {i} ({c},{r}) seed {seed}");
            // Pixel centres.
            assert!((xy[2 * i] * W as f32 - c as f32 - 0.5).abs() < 1e-4);
        }
        assert_eq!(lab.iter().filter(|&&l| l == 1).count(), 16);
        assert_eq!(lab.iter().filter(|&&l| l == 2).count(), 8);
        assert_eq!(lab.iter().filter(|&&l| l == 3).count(), 8);
        // Grouped in quota order.
        assert!(lab.windows(2).all(|w| w[0] <= w[1]));
    }
}

#[test]
fn deterministic_from_the_seed_and_varies_with_it() {
    let m = scene();
    let cfg = SamplingConfig::pull_cube_tool();
    let a = sample(&cfg, &m, ViewRole::External, 42);
    let b = sample(&cfg, &m, ViewRole::External, 42);
    let c = sample(&cfg, &m, ViewRole::External, 43);
    assert_eq!(a, b);
    assert_ne!(a.0, c.0);
    // A reused scratch gives the same answer as a fresh one.
    let s = Sampler::new(cfg).unwrap();
    let map = LabelMap::new(&m, W, H).unwrap();
    let mut scratch = Scratch::new();
    let mut xy = vec![0.0; 64];
    let mut lab = vec![0; 32];
    for seed in [1, 42, 7, 42] {
        s.sample_view(
            ViewRole::External,
            &map,
            seed,
            &mut scratch,
            &mut xy,
            &mut lab,
        )
        .unwrap();
    }
    assert_eq!((xy, lab), a);
}

#[test]
fn distinct_pixels_when_the_mask_is_large_enough() {
    let m = scene();
    let (xy, _) = sample(&SamplingConfig::pull_cube_tool(), &m, ViewRole::External, 3);
    let mut pts: Vec<(usize, usize)> = xy.chunks(2).map(|c| pixel_of(c[0], c[1])).collect();
    pts.sort();
    pts.dedup();
    assert_eq!(pts.len(), 32);
}

#[test]
fn wrist_and_atm_use_the_double_grid() {
    let m = scene();
    let grid: Vec<f32> = double_grid(32).into_iter().flatten().collect();
    let (xy, lab) = sample(&SamplingConfig::pull_cube_tool(), &m, ViewRole::Wrist, 5);
    assert_eq!(xy, grid);
    assert!(lab.iter().all(|&l| l == GRID_LABEL));
    let (xy, _) = sample(&SamplingConfig::atm_grid(), &m, ViewRole::External, 5);
    assert_eq!(xy, grid);
}

#[test]
fn empty_class_quota_goes_to_present_classes() {
    let mut m = scene();
    m.iter_mut().filter(|l| **l == 2).for_each(|l| *l = 0);
    let s = Sampler::new(SamplingConfig::pull_cube_tool()).unwrap();
    let map = LabelMap::new(&m, W, H).unwrap();
    let mut xy = vec![0.0; 64];
    let mut lab = vec![0; 32];
    let summary = s
        .sample_view(
            ViewRole::External,
            &map,
            9,
            &mut Scratch::new(),
            &mut xy,
            &mut lab,
        )
        .unwrap();
    assert_eq!(summary, SampleSummary::Masks { empty_classes: 1 });
    assert_eq!(lab.iter().filter(|&&l| l == 1).count(), 21);
    assert_eq!(lab.iter().filter(|&&l| l == 3).count(), 11);
    for (i, &l) in lab.iter().enumerate() {
        let (c, r) = pixel_of(xy[2 * i], xy[2 * i + 1]);
        assert_eq!(m[r * W + c], l);
    }
}

#[test]
fn no_class_present_falls_back_to_the_grid() {
    let m = vec![0u8; W * H];
    let s = Sampler::new(SamplingConfig::pull_cube_tool()).unwrap();
    let map = LabelMap::new(&m, W, H).unwrap();
    let mut xy = vec![0.0; 64];
    let mut lab = vec![9; 32];
    let summary = s
        .sample_view(
            ViewRole::External,
            &map,
            9,
            &mut Scratch::new(),
            &mut xy,
            &mut lab,
        )
        .unwrap();
    assert_eq!(summary, SampleSummary::GridFallback);
    assert_eq!(
        xy,
        double_grid(32).into_iter().flatten().collect::<Vec<_>>()
    );
    assert!(lab.iter().all(|&l| l == GRID_LABEL));
}

#[test]
fn grid_rule_fills_the_empty_class_slots_with_grid_points() {
    let mut m = scene();
    m.iter_mut().filter(|l| **l == 1).for_each(|l| *l = 0);
    let mut cfg = SamplingConfig::pull_cube_tool();
    cfg.empty_mask = EmptyMaskRule::Grid;
    let (xy, lab) = sample(&cfg, &m, ViewRole::External, 1);
    let grid: Vec<f32> = double_grid(32).into_iter().flatten().collect();
    assert_eq!(&xy[..32], &grid[..32]);
    assert!(lab[..16].iter().all(|&l| l == GRID_LABEL));
    assert!(lab[16..24].iter().all(|&l| l == 2));
    assert!(lab[24..].iter().all(|&l| l == 3));
}

#[test]
fn tiny_masks_repeat_pixels_and_min_pixels_counts_as_empty() {
    let mut m = vec![0u8; W * H];
    m[5 * W + 7] = 3; // one cube pixel
    for x in 0..W {
        m[10 * W + x] = 1;
    }
    let cfg = SamplingConfig::pull_cube_tool();
    let (xy, lab) = sample(&cfg, &m, ViewRole::External, 2);
    // Tool empty: 16:8 split of its 8 -> gripper 21, cube 11 on a single pixel.
    let cube: Vec<_> = (0..32).filter(|&i| lab[i] == 3).collect();
    assert_eq!(cube.len(), 11);
    for i in cube {
        assert_eq!(pixel_of(xy[2 * i], xy[2 * i + 1]), (7, 5));
    }
    let mut strict = cfg;
    strict.min_mask_pixels = 2;
    let (_, lab) = sample(&strict, &m, ViewRole::External, 2);
    assert_eq!(lab.iter().filter(|&&l| l == 1).count(), 32);
}

#[test]
fn bad_inputs_are_typed_errors() {
    assert!(matches!(
        LabelMap::new(&[0u8; 5], 2, 3),
        Err(SampleError::LabelMapSize { len: 5, .. })
    ));
    assert!(matches!(
        LabelMap::new(&[], 0, 3),
        Err(SampleError::EmptyLabelMap { .. })
    ));
    let s = Sampler::new(SamplingConfig::pull_cube_tool()).unwrap();
    let m = scene();
    let map = LabelMap::new(&m, W, H).unwrap();
    let mut lab = vec![0; 32];
    assert_eq!(
        s.sample_view(
            ViewRole::External,
            &map,
            0,
            &mut Scratch::new(),
            &mut [0.0; 10],
            &mut lab
        ),
        Err(SampleError::PointsLen {
            got: 10,
            expected: 64
        })
    );
    let mut cfg = SamplingConfig::pull_cube_tool();
    cfg.quotas[0].count = 3;
    assert!(Sampler::new(cfg).is_err());
    let mut cfg = SamplingConfig::pull_cube_tool();
    cfg.quotas.push(ClassQuota {
        name: "bg".into(),
        label: 0,
        count: 0,
    });
    assert!(Sampler::new(cfg).is_err());
    let mut cfg = SamplingConfig::pull_cube_tool();
    cfg.quotas[1].label = 1;
    assert!(Sampler::new(cfg).is_err());
}

#[test]
fn config_round_trips_through_json() {
    let cfg = SamplingConfig::pull_cube_tool();
    let json = serde_json::to_string(&cfg).unwrap();
    assert!(json.contains("\"mode\":\"masks\""));
    assert!(json.contains("\"grid_roles\":[\"wrist\"]"));
    let back: SamplingConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, cfg);
    let minimal: SamplingConfig =
        serde_json::from_str(r#"{"mode":"grid","points_per_view":32}"#).unwrap();
    assert_eq!(minimal, SamplingConfig::atm_grid());
}

mod props {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn any_label_map_gives_points_in_masks(labels in proptest::collection::vec(0u8..5, W * H), seed in any::<u64>()) {
            let cfg = SamplingConfig::pull_cube_tool();
            let (xy, lab) = sample(&cfg, &labels, ViewRole::External, seed);
            prop_assert_eq!(lab.len(), 32);
            for (i, &l) in lab.iter().enumerate() {
                let (x, y) = (xy[2 * i], xy[2 * i + 1]);
                prop_assert!((0.0..1.0).contains(&x) && (0.0..1.0).contains(&y));
                if l != GRID_LABEL {
                    let (c, r) = pixel_of(x, y);
                    prop_assert_eq!(labels[r * W + c], l);
                }
            }
        }
    }
}
