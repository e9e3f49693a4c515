//! Writer -> reader round trip, validation errors, ground-truth lookup.
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use samtm_dataset::{
    ground_truth_track, names, ActionSpace, ClassMeta, Episode, EpisodeErrorKind, EpisodeMeta,
    EpisodeWriter, Frame, GtSource, ViewMeta, ViewRole,
};

const W: usize = 16;
const H: usize = 12;
const T: usize = 5;
const P: usize = 4;

fn meta(actions: bool) -> EpisodeMeta {
    EpisodeMeta {
        task: "Synthetic-v0".into(),
        instruction: "move the square".into(),
        seed: 3,
        control_hz: 20.0,
        views: vec![
            ViewMeta {
                name: "ext".into(),
                role: ViewRole::External,
                width: W,
                height: H,
            },
            ViewMeta {
                name: "hand".into(),
                role: ViewRole::Wrist,
                width: W,
                height: H,
            },
        ],
        classes: vec![
            ClassMeta {
                label: 1,
                name: "square".into(),
                prompt: "red square".into(),
            },
            ClassMeta {
                label: 2,
                name: "bar".into(),
                prompt: "blue bar".into(),
            },
        ],
        proprio_names: vec!["x".into(), "y".into(), "g".into()],
        action_space: actions.then(|| ActionSpace {
            control_mode: "delta_xy".into(),
            names: vec!["dx".into(), "dy".into()],
            low: vec![-1.0, -1.0],
            high: vec![1.0, 1.0],
        }),
        success: true,
        num_steps: 0,
        source: "synthetic".into(),
        extra: Default::default(),
    }
}

/// A 2x2 square of class 1 moving right one pixel per step; its 4 pixel centres are tracked;
/// point 3 of class 2 sits still at (1.5, 10.5).
fn write(path: &Path, actions: bool) -> EpisodeMeta {
    let mut w =
        EpisodeWriter::new(meta(actions), vec![vec![1, 1, 1, 2], vec![1, 1, 1, 2]]).unwrap();
    w.set_task_embedding(vec![0.5; 8]);
    for t in 0..T {
        let mut seg = vec![0u8; W * H];
        for (r, c) in [(4, 2 + t), (4, 3 + t), (5, 2 + t), (5, 3 + t)] {
            seg[r * W + c] = 1;
        }
        seg[10 * W + 1] = 2;
        let rgb: Vec<u8> = seg.iter().flat_map(|&l| [l * 100, 0, 0]).collect();
        let px = |c: usize, r: usize| [(c as f32 + 0.5) / W as f32, (r as f32 + 0.5) / H as f32];
        let pts: Vec<f32> = [px(2 + t, 4), px(3 + t, 4), px(2 + t, 5), px(1, 10)]
            .into_iter()
            .flatten()
            .collect();
        let vis = [1u8, 1, u8::from(t < 3), 1];
        let frame = Frame {
            rgb: &rgb,
            seg: &seg,
            points: &pts,
            visible: &vis,
        };
        let act = [1.0f32, 0.0];
        w.push_step(
            &[frame, frame],
            &[t as f32, 0.0, 1.0],
            actions.then_some(&act[..]),
        )
        .unwrap();
    }
    w.finish(path).unwrap()
}

#[test]
fn round_trip_preserves_everything() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.safetensors");
    let written = write(&path, true);
    assert_eq!(written.num_steps, T);
    // No temporary left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    let ep = Episode::open(&path).unwrap();
    assert_eq!(ep.meta(), &written);
    assert_eq!(ep.num_steps(), T);
    assert_eq!(ep.num_views(), 2);
    assert_eq!(ep.proprio(2).unwrap(), &[2.0, 0.0, 1.0]);
    assert_eq!(ep.action(4).unwrap(), &[1.0, 0.0]);
    assert!(ep.action(5).is_none());
    assert_eq!(ep.task_embedding().unwrap(), &[0.5; 8]);
    let v = ep.view_by_name("ext").unwrap();
    assert_eq!(v.num_points(), P);
    assert_eq!(v.classes(), &[1, 1, 1, 2]);
    assert_eq!(v.visible(3).unwrap(), &[1, 1, 0, 1]);
    assert_eq!(v.seg(1).unwrap()[4 * W + 3], 1);
    assert_eq!(v.rgb(1).unwrap()[(4 * W + 3) * 3], 100);
    let p = v.points(2).unwrap();
    assert!((p[0] - 4.5 / W as f32).abs() < 1e-6);
    assert!(v.points(T).is_none());
    assert_eq!(v.label_map(0).unwrap().get(2, 4), Some(1));
}

#[test]
fn action_free_episodes_have_no_actions() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.safetensors");
    write(&path, false);
    let ep = Episode::open(&path).unwrap();
    assert!(!ep.has_actions());
    assert!(ep.action(0).is_none());
    assert!(ep.meta().action_space.is_none());
}

#[test]
fn writer_rejects_wrong_sizes() {
    let mut w = EpisodeWriter::new(meta(true), vec![vec![1], vec![1]]).unwrap();
    let rgb = vec![0u8; W * H * 3];
    let seg = vec![0u8; W * H];
    let f = Frame {
        rgb: &rgb,
        seg: &seg,
        points: &[0.5, 0.5],
        visible: &[1],
    };
    assert!(w.push_step(&[f], &[0.0; 3], Some(&[0.0, 0.0])).is_err());
    assert!(w.push_step(&[f, f], &[0.0; 2], Some(&[0.0, 0.0])).is_err());
    assert!(w.push_step(&[f, f], &[0.0; 3], None).is_err());
    let bad = Frame {
        seg: &seg[1..],
        ..f
    };
    assert!(w
        .push_step(&[f, bad], &[0.0; 3], Some(&[0.0, 0.0]))
        .is_err());
    w.push_step(&[f, f], &[0.0; 3], Some(&[0.0, 0.0])).unwrap();
    assert_eq!(w.num_steps(), 1);
}

#[test]
fn writer_refuses_invalid_content_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.safetensors");
    let mut w = EpisodeWriter::new(meta(false), vec![vec![1], vec![1]]).unwrap();
    let rgb = vec![0u8; W * H * 3];
    let mut seg = vec![0u8; W * H];
    seg[0] = 9; // not in the class table
    let f = Frame {
        rgb: &rgb,
        seg: &seg,
        points: &[0.5, 0.5],
        visible: &[1],
    };
    w.push_step(&[f, f], &[0.0; 3], None).unwrap();
    let err = w.finish(&path).unwrap_err().to_string();
    assert!(
        err.contains("obs/ext/seg") && err.contains("label 9"),
        "{err}"
    );
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// Rewrites a valid episode with `edit` applied to its tensors and metadata.
fn rewrite(
    src: &Path,
    dst: &Path,
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut HashMap<String, String>),
) {
    let bytes = std::fs::read(src).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, md) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut header = md.metadata().clone().unwrap();
    let mut tensors: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    edit(&mut tensors, &mut header);
    let views: Vec<_> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(dst, safetensors::serialize(views, Some(header)).unwrap()).unwrap();
}

fn open_err(
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut HashMap<String, String>),
) -> (EpisodeErrorKind, String) {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.safetensors");
    let bad = dir.path().join("bad.safetensors");
    write(&good, true);
    rewrite(&good, &bad, edit);
    let err = Episode::open(&bad).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("bad.safetensors"), "{msg}");
    (err.kind, msg)
}

fn find<'a>(
    t: &'a mut [(String, Dtype, Vec<usize>, Vec<u8>)],
    name: &str,
) -> &'a mut (String, Dtype, Vec<usize>, Vec<u8>) {
    t.iter_mut().find(|x| x.0 == name).unwrap()
}

#[test]
fn missing_tensor_is_named() {
    let (kind, msg) = open_err(|t, _| t.retain(|x| x.0 != "tracks/hand/visible"));
    assert!(
        matches!(kind, EpisodeErrorKind::MissingTensor { .. }),
        "{msg}"
    );
    assert!(msg.contains("tracks/hand/visible"));
}

#[test]
fn wrong_dtype_is_named() {
    let (kind, msg) = open_err(|t, _| {
        let x = find(t, names::PROPRIO);
        x.1 = Dtype::I32;
    });
    assert!(matches!(kind, EpisodeErrorKind::Dtype { .. }), "{msg}");
    assert!(msg.contains("proprio"));
}

#[test]
fn inconsistent_steps_are_caught() {
    let (kind, msg) = open_err(|t, _| {
        let x = find(t, names::ACTIONS);
        x.2 = vec![T - 1, 2];
        x.3.truncate((T - 1) * 2 * 4);
    });
    assert!(matches!(kind, EpisodeErrorKind::Shape { .. }), "{msg}");
    assert!(msg.contains("actions"));
}

#[test]
fn labels_outside_the_table_are_caught() {
    let (kind, msg) = open_err(|t, _| {
        let x = find(t, "tracks/ext/class");
        x.3[1] = 7;
    });
    assert!(
        matches!(
            kind,
            EpisodeErrorKind::LabelOutsideTable {
                label: 7,
                index: 1,
                ..
            }
        ),
        "{msg}"
    );
}

#[test]
fn non_finite_values_are_caught() {
    let (kind, msg) = open_err(|t, _| {
        let x = find(t, "tracks/ext/points");
        x.3[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert!(
        matches!(kind, EpisodeErrorKind::NonFinite { index: 2, .. }),
        "{msg}"
    );
}

#[test]
fn visibility_must_be_binary() {
    let (kind, _) = open_err(|t, _| find(t, "tracks/ext/visible").3[0] = 2);
    assert!(matches!(kind, EpisodeErrorKind::NotBinary { value: 2, .. }));
}

#[test]
fn unknown_tensors_and_versions_are_rejected() {
    let (kind, msg) = open_err(|t, _| {
        t.push(("obs/extt/rgb".into(), Dtype::U8, vec![1], vec![0]));
    });
    assert!(
        matches!(kind, EpisodeErrorKind::UnexpectedTensor { .. }),
        "{msg}"
    );
    let (kind, _) = open_err(|_, h| {
        h.insert("version".into(), "2".into());
    });
    assert!(matches!(kind, EpisodeErrorKind::Version { .. }));
    let (kind, _) = open_err(|_, h| {
        h.remove("meta");
    });
    assert!(matches!(
        kind,
        EpisodeErrorKind::MissingMetadata { key: "meta" }
    ));
    let (kind, _) = open_err(|t, _| t.retain(|x| x.0 != names::ACTIONS));
    assert!(matches!(
        kind,
        EpisodeErrorKind::Meta {
            field: "action_space",
            ..
        }
    ));
}

#[test]
fn garbage_and_missing_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.safetensors");
    std::fs::write(&p, b"not a safetensors file").unwrap();
    assert!(matches!(
        Episode::open(&p).unwrap_err().kind,
        EpisodeErrorKind::Safetensors(_)
    ));
    assert!(matches!(
        Episode::open(dir.path().join("none")).unwrap_err().kind,
        EpisodeErrorKind::Io(_)
    ));
}

#[test]
fn ground_truth_follows_the_nearest_same_class_point() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.safetensors");
    write(&path, true);
    let ep = Episode::open(&path).unwrap();
    let v = ep.view(0).unwrap();
    let (mut xy, mut vis) = (vec![0.0; 8], vec![0u8; 4]);
    // Query a bit right of the square's top-right pixel at t=1 (pixel (4,4)).
    let q = [4.9 / W as f32, 4.5 / H as f32];
    let src = ground_truth_track(&v, 1, q, 1, 4, &mut xy, &mut vis).unwrap();
    match src {
        GtSource::Nearest { index, distance_px } => {
            assert_eq!(index, 1);
            assert!((distance_px - 0.4).abs() < 1e-4);
        }
        other => panic!("{other:?}"),
    }
    // Moves one pixel right per step, starting at the query; clamped after the last step.
    for k in 0..4 {
        let s = (1 + k).min(T - 1) - 1;
        assert!(
            (xy[2 * k] - (q[0] + s as f32 / W as f32)).abs() < 1e-6,
            "{k}"
        );
        assert!((xy[2 * k + 1] - q[1]).abs() < 1e-6);
    }
    assert_eq!(vis, vec![1, 1, 1, 1]);
    // A grid point (class 0) on the square takes the square's class.
    let src = ground_truth_track(
        &v,
        0,
        [2.5 / W as f32, 5.5 / H as f32],
        0,
        4,
        &mut xy,
        &mut vis,
    )
    .unwrap();
    assert!(matches!(src, GtSource::Nearest { index: 2, .. }));
    assert_eq!(vis, vec![1, 1, 1, 0]); // point 2 is hidden from t = 3
                                       // On background it stands still.
    let q = [0.9, 0.1];
    assert_eq!(
        ground_truth_track(&v, 0, q, 0, 4, &mut xy, &mut vis).unwrap(),
        GtSource::Background
    );
    assert!(xy.chunks(2).all(|c| c == q));
    // Out-of-range step and wrong output sizes are errors.
    assert!(ground_truth_track(&v, T, q, 1, 4, &mut xy, &mut vis).is_err());
    assert!(ground_truth_track(&v, 0, q, 1, 3, &mut xy, &mut vis).is_err());
}

/// A moving camera's view tracks background points (class 0): a background query follows the
/// nearest one there, and stands still in a view that tracks none (a fixed camera).
#[test]
fn background_follows_tracked_background_points_where_a_view_has_them() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.safetensors");
    // View "ext": one square point; view "hand": that point and two background points that
    // move left one pixel per step (the camera moves right).
    let mut w = EpisodeWriter::new(meta(false), vec![vec![1], vec![1, 0, 0]]).unwrap();
    let px = |c: f32, r: f32| [(c + 0.5) / W as f32, (r + 0.5) / H as f32];
    for t in 0..T {
        let mut seg = vec![0u8; W * H];
        seg[4 * W + 2] = 1;
        let rgb = vec![0u8; W * H * 3];
        let square = px(2.0, 4.0);
        let hand: Vec<f32> = [square, px(10.0 - t as f32, 8.0), px(12.0 - t as f32, 1.0)]
            .into_iter()
            .flatten()
            .collect();
        let frames = [
            Frame {
                rgb: &rgb,
                seg: &seg,
                points: &square,
                visible: &[1],
            },
            Frame {
                rgb: &rgb,
                seg: &seg,
                points: &hand,
                visible: &[1, 1, 1],
            },
        ];
        w.push_step(&frames, &[0.0, 0.0, 0.0], None).unwrap();
    }
    w.finish(&path).unwrap();
    let ep = Episode::open(&path).unwrap();
    let (mut xy, mut vis) = (vec![0.0; 8], vec![0u8; 4]);
    let q = [9.0 / W as f32, 7.5 / H as f32];
    let src = ground_truth_track(&ep.view(1).unwrap(), 0, q, 0, 4, &mut xy, &mut vis).unwrap();
    assert!(matches!(src, GtSource::Nearest { index: 1, .. }), "{src:?}");
    for k in 0..4 {
        let s = k.min(T - 1) as f32;
        assert!((xy[2 * k] - (q[0] - s / W as f32)).abs() < 1e-6, "{k}");
        assert!((xy[2 * k + 1] - q[1]).abs() < 1e-6);
    }
    assert_eq!(
        ground_truth_track(&ep.view(0).unwrap(), 0, q, 0, 4, &mut xy, &mut vis).unwrap(),
        GtSource::Background
    );
    assert!(xy.chunks(2).all(|c| c == q));
}

#[test]
fn query_targets_combine_sampler_and_ground_truth() {
    use samtm_dataset::{sample_query_targets, QueryTargets, Sampler, SamplingConfig, Scratch};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.safetensors");
    write(&path, true);
    let ep = Episode::open(&path).unwrap();
    let mut cfg = SamplingConfig::pull_cube_tool();
    cfg.quotas.truncate(2); // square (1) and bar (2)
    cfg.quotas[0].count = 6;
    cfg.quotas[1].count = 2;
    cfg.points_per_view = 8;
    let sampler = Sampler::new(cfg).unwrap();
    let mut out = QueryTargets::default();
    let mut scratch = Scratch::new();
    let v = ep.view(0).unwrap();
    sample_query_targets(&v, 0, &sampler, 11, 3, &mut scratch, &mut out).unwrap();
    assert_eq!(out.query_xy.len(), 16);
    assert_eq!(out.track_xy.len(), 3 * 8 * 2);
    assert_eq!(&out.labels[..6], &[1; 6]);
    assert_eq!(&out.labels[6..], &[2; 2]);
    assert!(out.supervised.iter().all(|&s| s == 1));
    for i in 0..8 {
        // Step 0 is the query; square points move one pixel right per step, the bar stays.
        assert_eq!(out.track_xy[2 * i], out.query_xy[2 * i]);
        let dx = out.track_xy[(2 * 8 + i) * 2] - out.query_xy[2 * i];
        let expect = if out.labels[i] == 1 {
            2.0 / W as f32
        } else {
            0.0
        };
        assert!((dx - expect).abs() < 1e-6, "point {i}: {dx}");
    }
    // The wrist view uses the grid: background grid points stand still.
    let hand = ep.view(1).unwrap();
    sample_query_targets(&hand, 0, &sampler, 11, 3, &mut scratch, &mut out).unwrap();
    assert!(out.labels.iter().all(|&l| l == 0));
    assert!(sample_query_targets(&hand, T, &sampler, 11, 3, &mut scratch, &mut out).is_err());
}
