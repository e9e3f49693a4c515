//! A synthetic task for the training tests: three coloured squares circling the image centre.
//!
//! Every square's centre moves on a circle around the centre at `OMEGA` rad/step, so a point's
//! future is a function of where it is now (the planner can learn it from one frame). Tracked
//! points are a 4 x 4 grid on each square, exact. View `cam` (external) sees the scene, view
//! `wrist` (wrist role, grid queries) a mirrored copy. Proprio is square 1's centre and the
//! episode phase; the action is square 1's next displacement (scaled), a simple rule of the
//! observation.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::Path;

use samtm_dataset::{
    ActionSpace, ClassMeta, EpisodeMeta, EpisodeWriter, Frame, ViewMeta, ViewRole,
};
use samtm_models::{
    CheckpointConfig, Ensembling, Normalization, PlannerConfig, PolicyConfig, Preset, Stats,
    Variant, ViewSpec,
};
use samtm_sampler::{ClassQuota, EmptyMaskRule, SamplingConfig, SamplingMode};

pub const SIZE: usize = 32;
pub const STEPS: usize = 24;

/// The layout of the generated episodes.
#[derive(Debug, Clone)]
pub struct Spec {
    pub size: usize,
    pub steps: usize,
    pub views: [&'static str; 2],
    pub classes: [&'static str; 3],
    /// Proprio values (the first three carry the signal, the rest are 0).
    pub proprio_dim: usize,
    /// Action values (the first two carry the signal, the rest are 0).
    pub action_dim: usize,
    /// Proprio carries square 1's centre (else zeros there: only the images show where it is,
    /// so a vision-blind policy can do no better than the mean action).
    pub proprio_shows_square: bool,
    /// Each episode's squares circle at a speed and direction of its own (`OMEGA` times
    /// +-[1.5, 3]): one frame does not show where square 1 goes next, its future track does.
    pub speed_varies: bool,
    /// Added to every action value (0 in the standard layouts): a mean far from 0, which
    /// actions read in normalised units instead of raw ones would miss.
    pub action_offset: f32,
}

impl Spec {
    /// 32 x 32, proprio 3, action 2: the learning test.
    pub fn tiny() -> Self {
        Self {
            size: SIZE,
            steps: STEPS,
            views: ["cam", "wrist"],
            classes: ["red", "green", "blue"],
            proprio_dim: 3,
            action_dim: 2,
            proprio_shows_square: true,
            speed_varies: false,
            action_offset: 0.0,
        }
    }

    /// The tiny layout with proprio = (0, 0, phase) and a speed per episode: neither the
    /// proprio nor one frame shows the action, the squares' future tracks do.
    pub fn tiny_tracks_carry_the_action() -> Self {
        Self {
            proprio_shows_square: false,
            speed_varies: true,
            ..Self::tiny()
        }
    }

    /// The tiny layout with proprio = (0, 0, phase): the action is visible in the images only.
    pub fn tiny_blind_proprio() -> Self {
        Self {
            proprio_shows_square: false,
            ..Self::tiny()
        }
    }

    /// The PullCubeTool layout (128 x 128 base_camera + hand_camera, classes 1..3 as the
    /// default sampling config, proprio 9, action 7), for serving with samtm-small.
    pub fn pull_cube_tool_like(steps: usize) -> Self {
        Self {
            size: 128,
            steps,
            views: ["base_camera", "hand_camera"],
            classes: ["gripper", "L-shaped tool", "cube"],
            proprio_dim: 9,
            action_dim: 7,
            proprio_shows_square: true,
            speed_varies: false,
            action_offset: 0.0,
        }
    }
}
pub const OMEGA: f32 = 0.09;
pub const HORIZON: usize = 8;
const SIDES: [f32; 3] = [7.0, 5.0, 5.0];
const COLOURS: [[u8; 3]; 3] = [[230, 40, 40], [40, 220, 60], [50, 80, 240]];
const ACTION_SCALE: f32 = 1.0;

fn lcg(state: &mut u64) -> f32 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*state >> 33) as f32) / ((1u64 << 31) as f32)
}

struct Square {
    radius: f32,
    phase: f32,
    /// Radians per step.
    omega: f32,
}

fn centre(s: &Square, t: f32, size: usize) -> (f32, f32) {
    let scale = size as f32 / SIZE as f32;
    let c = size as f32 / 2.0;
    let a = s.phase + s.omega * t;
    (
        c + scale * s.radius * a.cos(),
        c + scale * s.radius * a.sin(),
    )
}

type Rendered = (Vec<u8>, Vec<u8>, Vec<f32>, Vec<u8>);

fn render(squares: &[Square], t: usize, mirror: bool, size: usize) -> Rendered {
    let scale = size as f32 / SIZE as f32;
    let mut rgb = vec![0u8; size * size * 3];
    let mut seg = vec![0u8; size * size];
    for y in 0..size {
        for x in 0..size {
            let i = y * size + x;
            let g = 50 + ((x * 7 + y * 13) % 11) as u8;
            rgb[i * 3..i * 3 + 3].copy_from_slice(&[g, g, g]);
        }
    }
    let mut points = Vec::new();
    let mut visible = Vec::new();
    for (k, s) in squares.iter().enumerate() {
        let (mut cx, cy) = centre(s, t as f32, size);
        if mirror {
            cx = size as f32 - cx;
        }
        let side = SIDES[k] * scale;
        let half = side / 2.0;
        for y in 0..size {
            for x in 0..size {
                let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
                if (px - cx).abs() < half && (py - cy).abs() < half {
                    let i = y * size + x;
                    rgb[i * 3..i * 3 + 3].copy_from_slice(&COLOURS[k]);
                    seg[i] = k as u8 + 1;
                }
            }
        }
        for gy in 0..4 {
            for gx in 0..4 {
                let ox = ((gx as f32 + 0.5) / 4.0 - 0.5) * side;
                let oy = ((gy as f32 + 0.5) / 4.0 - 0.5) * side;
                let (x, y) = ((cx + ox) / size as f32, (cy + oy) / size as f32);
                points.extend_from_slice(&[x, y]);
                visible.push(u8::from((0.0..1.0).contains(&x) && (0.0..1.0).contains(&y)));
            }
        }
    }
    (rgb, seg, points, visible)
}

fn meta(seed: u64, spec: &Spec) -> EpisodeMeta {
    EpisodeMeta {
        task: "CirclingSquares-v0".into(),
        instruction: "follow the red square".into(),
        seed,
        control_hz: 10.0,
        views: vec![
            ViewMeta {
                name: spec.views[0].into(),
                role: ViewRole::External,
                width: spec.size,
                height: spec.size,
            },
            ViewMeta {
                name: spec.views[1].into(),
                role: ViewRole::Wrist,
                width: spec.size,
                height: spec.size,
            },
        ],
        classes: spec
            .classes
            .iter()
            .enumerate()
            .map(|(i, n)| ClassMeta {
                label: i as u8 + 1,
                name: (*n).into(),
                prompt: format!("{n} square"),
            })
            .collect(),
        proprio_names: (0..spec.proprio_dim).map(|i| format!("p{i}")).collect(),
        action_space: Some(ActionSpace {
            control_mode: "delta_xy".into(),
            names: (0..spec.action_dim).map(|i| format!("a{i}")).collect(),
            low: vec![-1.0; spec.action_dim],
            high: vec![1.0; spec.action_dim],
        }),
        success: true,
        num_steps: 0,
        source: "synthetic".into(),
        extra: BTreeMap::new(),
    }
}

/// Writes `n` episodes of the tiny layout into `dir` (`ep_000.safetensors`, ...).
pub fn write_dataset(dir: &Path, n: usize, seed: u64) {
    write_dataset_with(dir, n, seed, &Spec::tiny());
}

/// Writes `n` episodes of layout `spec` into `dir`; all carry actions.
pub fn write_dataset_with(dir: &Path, n: usize, seed: u64, spec: &Spec) {
    write_dataset_labelled(dir, n, n, seed, spec);
}

/// Writes `n` episodes of layout `spec` into `dir`; the first `labelled` carry actions, the
/// others are action-free (videos).
pub fn write_dataset_labelled(dir: &Path, n: usize, labelled: usize, seed: u64, spec: &Spec) {
    std::fs::create_dir_all(dir).unwrap();
    let classes: Vec<u8> = (1..=3u8).flat_map(|c| std::iter::repeat_n(c, 16)).collect();
    let size = spec.size;
    for e in 0..n {
        let mut state = seed ^ (e as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut squares: Vec<Square> = (0..3)
            .map(|_| Square {
                radius: 5.0 + 6.0 * lcg(&mut state),
                phase: std::f32::consts::TAU * lcg(&mut state),
                omega: OMEGA,
            })
            .collect();
        if spec.speed_varies {
            // Drawn after the layout, so the squares' places are those of the fixed-speed set.
            let (speed, clockwise) = (1.5 + 1.5 * lcg(&mut state), lcg(&mut state) < 0.5);
            let omega = if clockwise { -OMEGA } else { OMEGA } * speed;
            for s in &mut squares {
                s.omega = omega;
            }
        }
        let mut m = meta(e as u64, spec);
        if e >= labelled {
            m.action_space = None;
        }
        let mut w = EpisodeWriter::new(m, vec![classes.clone(), classes.clone()]).unwrap();
        for t in 0..spec.steps {
            let a = render(&squares, t, false, size);
            let b = render(&squares, t, true, size);
            let frames = [
                Frame {
                    rgb: &a.0,
                    seg: &a.1,
                    points: &a.2,
                    visible: &a.3,
                },
                Frame {
                    rgb: &b.0,
                    seg: &b.1,
                    points: &b.2,
                    visible: &b.3,
                },
            ];
            let (x0, y0) = centre(&squares[0], t as f32, size);
            let (x1, y1) = centre(&squares[0], t as f32 + 1.0, size);
            let mut proprio = vec![0f32; spec.proprio_dim];
            proprio[..3].copy_from_slice(&[
                x0 / size as f32,
                y0 / size as f32,
                t as f32 / spec.steps as f32,
            ]);
            if !spec.proprio_shows_square {
                proprio[..2].fill(0.0);
            }
            let scale = SIZE as f32 / size as f32;
            let mut action = vec![spec.action_offset; spec.action_dim];
            action[..2].copy_from_slice(&[
                (x1 - x0) * scale * ACTION_SCALE + spec.action_offset,
                (y1 - y0) * scale * ACTION_SCALE + spec.action_offset,
            ]);
            w.push_step(&frames, &proprio, (e < labelled).then_some(&action[..]))
                .unwrap();
        }
        w.finish(dir.join(format!("ep_{e:03}.safetensors")))
            .unwrap();
    }
}

/// A tiny planner (2 layers of width 32) for 32 x 32 frames.
pub fn tiny_planner() -> PlannerConfig {
    PlannerConfig {
        image_size: SIZE,
        patch_size: 8,
        num_points: 8,
        horizon: HORIZON,
        track_patch: HORIZON,
        width: 48,
        depth: 2,
        heads: 2,
        head_dim: 24,
        mlp_dim: 96,
        task_dim: 8,
        dropout: 0.0,
        mask_ratio: 0.5,
    }
}

/// A tiny policy matching [`tiny_planner`].
pub fn tiny_policy() -> PolicyConfig {
    PolicyConfig {
        image_size: SIZE,
        num_views: 2,
        num_points: 8,
        horizon: HORIZON,
        patch_mid_channels: 8,
        spatial_width: 32,
        spatial_depth: 1,
        spatial_heads: 2,
        spatial_head_dim: 16,
        spatial_mlp_dim: 64,
        shared_point_dims: 8,
        spatial_out_dim: 32,
        temporal_width: 32,
        temporal_depth: 1,
        temporal_heads: 2,
        temporal_head_dim: 16,
        temporal_mlp_dim: 64,
        window: 4,
        head_hidden: 64,
        action_dim: 2,
        chunk: 4,
        proprio_dims: vec![2, 1],
        task_dim: 8,
        zero_tracks: false,
        language_token: false,
        view_points: Vec::new(),
        dropout: 0.0,
        drop_path: 0.0,
        head_proprio: false,
        head_track_norm: false,
        spatial_token_norm: false,
        head_plan: false,
        head_plan_groups: Vec::new(),
        head_plan_height: false,
        head_linear: false,
        head_plan_without_change: false,
        head_plan_noise: 0.0,
        head_plan_steps: Vec::new(),
        head_plan_read_groups: Vec::new(),
        head_plan_relative: false,
    }
}

/// Mask quotas on the three squares (4 red, 2 green, 2 blue), grid on the wrist view.
pub fn sampling() -> SamplingConfig {
    let q = |name: &str, label: u8, count: u32| ClassQuota {
        name: name.into(),
        label,
        count,
    };
    SamplingConfig {
        mode: SamplingMode::Masks,
        quotas: vec![q("red", 1, 4), q("green", 2, 2), q("blue", 3, 2)],
        points_per_view: 8,
        grid_roles: vec![ViewRole::Wrist],
        empty_mask: EmptyMaskRule::Redistribute,
        min_mask_pixels: 1,
        draw: Default::default(),
    }
}

/// The checkpoint config the planner run is given.
pub fn tiny_config() -> CheckpointConfig {
    let mut c = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm);
    c.preset = None; // tiny networks: no preset's sizes
    let policy = tiny_policy();
    c.image_size = SIZE;
    c.views = vec![
        ViewSpec {
            name: "cam".into(),
            role: ViewRole::External,
        },
        ViewSpec {
            name: "wrist".into(),
            role: ViewRole::Wrist,
        },
    ];
    c.chunk = policy.chunk;
    c.ensembling = Ensembling {
        period: 1,
        decay: 0.01,
    };
    c.sampling = sampling();
    c.normalization = Normalization {
        proprio: policy
            .proprio_dims
            .iter()
            .map(|&d| Stats::identity(d))
            .collect(),
        actions: Stats::identity(policy.action_dim),
    };
    c.planner = tiny_planner();
    c.policy = policy;
    c.validate().unwrap();
    c
}
