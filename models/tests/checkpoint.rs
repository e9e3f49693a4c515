//! Checkpoint directory: save/load round trip, precise load errors, and the batched step path.

mod common;

use candle_core::{DType, Device, IndexOp, Tensor};
use samtm_models::{
    Checkpoint, CheckpointConfig, ModelError, PolicyHistory, PolicyStepInput, Preset, Variant,
};
use samtm_sampler::SamplingConfig;

/// A fixture-sized config (fast to build and run).
fn tiny_config(variant: Variant) -> CheckpointConfig {
    let spec = common::spec(&common::fixture_dir("policy_atm"));
    let mut cfg = CheckpointConfig::for_preset(Preset::SamtmSmall, variant);
    cfg.preset = None; // tiny networks: no preset's sizes
    cfg.planner = spec.planner;
    cfg.policy = spec.policy.expect("policy");
    cfg.policy.chunk = 4;
    cfg.chunk = 4;
    if variant == Variant::Bc {
        cfg.policy.zero_tracks = true;
        cfg.policy.language_token = true;
    }
    cfg.image_size = cfg.policy.image_size;
    let mut sampling = SamplingConfig::atm_grid();
    sampling.points_per_view = cfg.policy.num_points as u32;
    cfg.sampling = sampling;
    cfg
}

fn step_inputs(cfg: &CheckpointConfig, b: usize, seed: f64) -> (Vec<Tensor>, Vec<Tensor>, Tensor) {
    let dev = Device::Cpu;
    let p = &cfg.policy;
    let images = (0..p.num_views)
        .map(|v| {
            // The same frame in every batch row, so rows differ only by their history.
            let t = Tensor::arange(0f32, (3 * p.image_size * p.image_size) as f32, &dev)
                .expect("arange")
                .reshape((1, 3, p.image_size, p.image_size))
                .expect("reshape")
                .repeat((b, 1, 1, 1))
                .expect("repeat");
            (t * (0.37 + seed + v as f64))
                .expect("mul")
                .sin()
                .expect("sin")
                .affine(127.0, 128.0)
                .expect("affine")
        })
        .collect();
    let proprio = p
        .proprio_dims
        .iter()
        .map(|&d| {
            (Tensor::ones((b, d), DType::F32, &dev).expect("ones") * (0.1 * seed)).expect("mul")
        })
        .collect();
    let task = Tensor::ones((b, p.task_dim), DType::F32, &dev).expect("task");
    (images, proprio, task)
}

fn points(cfg: &CheckpointConfig, b: usize) -> Tensor {
    let n = cfg.policy.num_points;
    let flat: Vec<f32> = samtm_models::double_grid(n)
        .into_iter()
        .flat_map(|p| p.into_iter())
        .collect();
    Tensor::from_vec(flat, (1, n, 2), &Device::Cpu)
        .expect("grid")
        .repeat((b, 1, 1))
        .expect("repeat")
}

/// A step's images, proprio, task and the planner's tracks on the grid points.
struct StepData {
    images: Vec<Tensor>,
    tracks: Vec<Tensor>,
    proprio: Vec<Tensor>,
    task: Tensor,
}

impl StepData {
    fn new(ck: &Checkpoint, seed: f64, b: usize) -> Self {
        let cfg = &ck.config;
        let (images, proprio, task) = step_inputs(cfg, b, seed);
        let pts = points(cfg, b);
        let tracks: Vec<Tensor> = images
            .iter()
            .map(|img| {
                ck.planner
                    .forward(img, &pts, &task, false, false)
                    .expect("planner")
                    .tracks
            })
            .collect();
        Self {
            images,
            tracks,
            proprio,
            task,
        }
    }

    fn input(&self) -> PolicyStepInput<'_> {
        PolicyStepInput {
            images: &self.images,
            tracks: &self.tracks,
            proprio: &self.proprio,
            task: &self.task,
        }
    }
}

fn run_step(ck: &Checkpoint, seed: f64, b: usize, histories: &mut [PolicyHistory]) -> Tensor {
    let data = StepData::new(ck, seed, b);
    ck.policy.step(&data.input(), histories).expect("step")
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let ck =
        Checkpoint::init_with_config(tiny_config(Variant::Samtm), 3, &Device::Cpu).expect("init");
    let dir = tempfile::tempdir().expect("tmp");
    ck.save(dir.path()).expect("save");
    let loaded = Checkpoint::load(dir.path(), &Device::Cpu).expect("load");
    assert_eq!(loaded.config, ck.config);
    let mut h1 = vec![PolicyHistory::new()];
    let mut h2 = vec![PolicyHistory::new()];
    for s in 0..2 {
        let a = run_step(&ck, s as f64, 1, &mut h1);
        let b = run_step(&loaded, s as f64, 1, &mut h2);
        assert_eq!(a.dims(), &[1, 4, 7]);
        assert_eq!(common::max_abs_diff(&a, &b), 0.0);
    }
    // No temporary files are left behind.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .expect("ls")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(
        sorted,
        ["config.json", "planner.safetensors", "policy.safetensors"]
    );
}

#[test]
fn init_random_is_deterministic_in_the_seed() {
    let a = Checkpoint::init_with_config(tiny_config(Variant::Atm), 11, &Device::Cpu).expect("a");
    let b = Checkpoint::init_with_config(tiny_config(Variant::Atm), 11, &Device::Cpu).expect("b");
    let c = Checkpoint::init_with_config(tiny_config(Variant::Atm), 12, &Device::Cpu).expect("c");
    let key = "policy_head.net.0.weight";
    let (ta, tb, tc) = (
        &a.policy_tensors()[key],
        &b.policy_tensors()[key],
        &c.policy_tensors()[key],
    );
    assert_eq!(common::max_abs_diff(ta, tb), 0.0);
    assert!(common::max_abs_diff(ta, tc) > 0.0);
}

#[test]
fn shape_mismatch_names_key_and_both_shapes() {
    let ck =
        Checkpoint::init_with_config(tiny_config(Variant::Atm), 5, &Device::Cpu).expect("init");
    let dir = tempfile::tempdir().expect("tmp");
    ck.save(dir.path()).expect("save");
    // Same weights, config claiming a wider policy head.
    let mut cfg = ck.config.clone();
    cfg.policy.head_hidden = 96;
    std::fs::write(
        dir.path().join("config.json"),
        serde_json::to_string(&cfg).expect("json"),
    )
    .expect("write");
    match Checkpoint::load(dir.path(), &Device::Cpu) {
        Err(ModelError::ShapeMismatch {
            key,
            expected,
            found,
            ..
        }) => {
            assert_eq!(key, "policy_head.net.0.weight");
            assert_eq!(expected, vec![96, cfg.policy.head_input_dim()]);
            assert_eq!(found, vec![64, cfg.policy.head_input_dim()]);
        }
        other => panic!("expected a shape mismatch, got {other:?}"),
    }
}

#[test]
fn missing_and_unexpected_tensors_are_named() {
    let ck =
        Checkpoint::init_with_config(tiny_config(Variant::Atm), 5, &Device::Cpu).expect("init");
    let dir = tempfile::tempdir().expect("tmp");
    let mut planner = ck.planner_tensors().clone();
    planner.remove("track_embed");
    samtm_models::save_parts(dir.path(), &ck.config, &planner, ck.policy_tensors()).expect("save");
    match Checkpoint::load(dir.path(), &Device::Cpu) {
        Err(ModelError::MissingTensor { key, expected, .. }) => {
            assert_eq!(key, "track_embed");
            assert_eq!(expected, vec![1, 4, 1, ck.config.planner.width]);
        }
        other => panic!("expected a missing tensor, got {other:?}"),
    }
    let mut planner = ck.planner_tensors().clone();
    planner.insert(
        "stray.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).expect("zeros"),
    );
    samtm_models::save_parts(dir.path(), &ck.config, &planner, ck.policy_tensors()).expect("save");
    match Checkpoint::load(dir.path(), &Device::Cpu) {
        Err(ModelError::UnexpectedTensors { first, count, .. }) => {
            assert_eq!((first.as_str(), count), ("stray.weight", 1));
        }
        other => panic!("expected unexpected tensors, got {other:?}"),
    }
}

#[test]
fn bad_config_is_a_typed_error() {
    let dir = tempfile::tempdir().expect("tmp");
    std::fs::write(
        dir.path().join("config.json"),
        "{\"format\": \"samtm-checkpoint\"}",
    )
    .expect("w");
    assert!(matches!(
        Checkpoint::load(dir.path(), &Device::Cpu),
        Err(ModelError::ConfigJson { .. })
    ));
    let mut cfg = tiny_config(Variant::Atm);
    cfg.version = 99;
    std::fs::write(
        dir.path().join("config.json"),
        serde_json::to_string(&cfg).expect("j"),
    )
    .expect("w");
    assert!(matches!(
        Checkpoint::load(dir.path(), &Device::Cpu),
        Err(ModelError::UnsupportedFormat { version: 99, .. })
    ));
}

/// Sessions with different history lengths batched in one call give the same chunks as each
/// session run alone.
#[test]
fn batched_sessions_with_different_histories_match_single_runs() {
    for variant in [Variant::Atm, Variant::Bc] {
        let ck = Checkpoint::init_with_config(tiny_config(variant), 9, &Device::Cpu).expect("init");
        // Session A has seen 2 steps, session B none.
        let mut ha = vec![PolicyHistory::new()];
        run_step(&ck, 0.0, 1, &mut ha);
        run_step(&ck, 1.0, 1, &mut ha);
        let mut hb = vec![PolicyHistory::new()];
        let mut batch = vec![ha[0].clone(), hb[0].clone()];
        let batched = run_step(&ck, 2.0, 2, &mut batch);
        let alone_a = run_step(&ck, 2.0, 1, &mut ha);
        let alone_b = run_step(&ck, 2.0, 1, &mut hb);
        let d_a = common::max_abs_diff(&batched.i(0..1).expect("a"), &alone_a);
        let d_b = common::max_abs_diff(&batched.i(1..2).expect("b"), &alone_b);
        assert!(d_a < 1e-5 && d_b < 1e-5, "{variant:?}: {d_a} {d_b}");
        assert_eq!((batch[0].len(), batch[1].len()), (3, 1));
    }
}

#[test]
fn bad_step_input_is_a_typed_error_and_keeps_history() {
    let ck =
        Checkpoint::init_with_config(tiny_config(Variant::Atm), 1, &Device::Cpu).expect("init");
    let cfg = &ck.config;
    let (images, proprio, task) = step_inputs(cfg, 1, 0.0);
    let mut h = vec![PolicyHistory::new()];
    let err = ck
        .policy
        .step(
            &PolicyStepInput {
                images: &images[..1],
                tracks: &[],
                proprio: &proprio,
                task: &task,
            },
            &mut h,
        )
        .expect_err("one view missing");
    assert!(matches!(err, ModelError::BadInput { .. }), "{err}");
    assert!(h[0].is_empty());
}

#[test]
fn presets_validate_and_have_the_documented_sizes() {
    for preset in Preset::ALL {
        for variant in [Variant::Samtm, Variant::Atm, Variant::Bc] {
            CheckpointConfig::for_preset(preset, variant)
                .validate()
                .expect("valid");
        }
    }
    let atm = CheckpointConfig::for_preset(Preset::Atm, Variant::Atm);
    assert_eq!(atm.policy.head_input_dim(), 2112);
    assert_eq!(atm.chunk, 1);
    assert!(CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm).chunk >= 8);
}

#[test]
fn a_preset_name_is_written_only_where_the_sizes_are_the_presets() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm);
    cfg.write(dir.path()).unwrap();
    let back = CheckpointConfig::read(dir.path()).unwrap();
    assert_eq!(back.preset, Some(Preset::SamtmSmall));
    // The shipped checkpoint's case: a width-128, depth-4 planner under the samtm-small name.
    cfg.planner.width = 128;
    cfg.planner.depth = 4;
    cfg.planner.heads = 4;
    cfg.planner.head_dim = 32;
    cfg.write(dir.path()).unwrap();
    let text = std::fs::read_to_string(dir.path().join("config.json")).unwrap();
    assert!(!text.contains("\"preset\""), "{text}");
    let back = CheckpointConfig::read(dir.path()).unwrap();
    assert_eq!(back.preset, None);
    assert_eq!(back.preset_name(), "custom");
    assert_eq!(back.planner.width, 128, "the real dimensions are recorded");
}

#[test]
fn hidden_proprio_groups_are_zeroed_and_the_others_normalised() {
    let mut cfg = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm);
    let dims = cfg.policy.proprio_dims.clone();
    assert!(dims.len() >= 2, "the preset has {dims:?}");
    let total: usize = dims.iter().sum();
    for stats in &mut cfg.normalization.proprio {
        stats.mean.iter_mut().for_each(|m| *m = 1.0);
        stats.std.iter_mut().for_each(|s| *s = 2.0);
    }
    cfg.hidden_proprio_groups = vec![1];
    cfg.validate().expect("valid");
    let mut row = vec![5.0f32; total];
    cfg.prepare_proprio(&mut row);
    // Group 0 is normalised, group 1 reads 0 whatever was sent.
    assert!(row[..dims[0]].iter().all(|&v| v == 2.0), "{row:?}");
    assert!(row[dims[0]..].iter().all(|&v| v == 0.0), "{row:?}");
    // A JSON round trip keeps the field; a group the policy lacks is refused.
    let json = serde_json::to_string(&cfg).expect("json");
    let back: CheckpointConfig = serde_json::from_str(&json).expect("parse");
    assert_eq!(back.hidden_proprio_groups, vec![1]);
    cfg.hidden_proprio_groups = vec![dims.len()];
    let err = cfg.validate().expect_err("out of range");
    assert!(err.to_string().contains("hidden_proprio_groups"), "{err}");
}

/// With `head_proprio` (and both BatchNorms: the head's tracks, the spatial token) the served
/// step path (the change read from the session's history) and the training window path (the
/// change read from the window, `prev_proprio` before it) give the same chunks, and the head
/// does read the change.
#[test]
fn head_proprio_step_path_matches_the_window_path() {
    let mut cfg = tiny_config(Variant::Samtm);
    cfg.policy.head_proprio = true;
    cfg.policy.head_track_norm = true;
    cfg.policy.spatial_token_norm = true;
    let ck = Checkpoint::init_with_config(cfg, 5, &Device::Cpu).expect("init");
    let cfg = &ck.config;
    let w = cfg.policy.window.min(3);
    assert!(w >= 2, "the fixture's window is {}", cfg.policy.window);
    let pts = points(cfg, 1);
    let mut histories = vec![PolicyHistory::new()];
    let (mut images, mut tracks, mut proprio, mut served) = (vec![], vec![], vec![], vec![]);
    let mut task = None;
    for s in 0..w {
        // Seeds 0, 2, 4: the proprio changes between steps.
        let (im, pr, tk) = step_inputs(cfg, 1, 2.0 * s as f64);
        let tr: Vec<Tensor> = im
            .iter()
            .map(|img| {
                ck.planner
                    .forward(img, &pts, &tk, false, false)
                    .expect("planner")
                    .tracks
            })
            .collect();
        let out = ck
            .policy
            .step(
                &PolicyStepInput {
                    images: &im,
                    tracks: &tr,
                    proprio: &pr,
                    task: &tk,
                },
                &mut histories,
            )
            .expect("step");
        served.push(out);
        images.push(im);
        tracks.push(tr);
        proprio.push(pr);
        task = Some(tk);
    }
    let task = task.expect("task");
    // (B=1, W, ...) per view / group.
    let stack = |per_step: &[Vec<Tensor>], i: usize| -> Tensor {
        let v: Vec<Tensor> = per_step.iter().map(|s| s[i].clone()).collect();
        Tensor::stack(&v, 1).expect("stack")
    };
    let nv = cfg.policy.num_views;
    let ng = cfg.policy.proprio_dims.len();
    let win_images: Vec<Tensor> = (0..nv).map(|i| stack(&images, i)).collect();
    let win_tracks: Vec<Tensor> = (0..nv).map(|i| stack(&tracks, i)).collect();
    let win_proprio: Vec<Tensor> = (0..ng).map(|g| stack(&proprio, g)).collect();
    let window = |prev: &[Tensor]| -> Tensor {
        ck.policy
            .forward_window(
                &samtm_models::PolicyWindowInput {
                    images: &win_images,
                    tracks: &win_tracks,
                    proprio: &win_proprio,
                    prev_proprio: prev,
                    task: &task,
                },
                false,
            )
            .expect("window")
    };
    // An episode start: the step before the window is its first step.
    let out = window(&proprio[0]);
    for (s, want) in served.iter().enumerate() {
        let got = out.i((.., s)).expect("step");
        let diff = common::max_abs_diff(&got, want);
        assert!(
            diff < 1e-4,
            "step {s}: window and served chunks differ by {diff}"
        );
    }
    // Another previous proprio changes the first step's chunk (the change is read) ...
    let other: Vec<Tensor> = proprio[0].iter().map(|p| (p + 1.0).expect("add")).collect();
    let moved = window(&other);
    let d0 = common::max_abs_diff(&moved.i((.., 0)).expect("s0"), &served[0]);
    assert!(d0 > 1e-4, "the head ignores the proprio change ({d0})");
    // ... and a window without it is refused with a typed error.
    let err = ck
        .policy
        .forward_window(
            &samtm_models::PolicyWindowInput {
                images: &win_images,
                tracks: &win_tracks,
                proprio: &win_proprio,
                prev_proprio: &[],
                task: &task,
            },
            false,
        )
        .expect_err("no prev_proprio");
    assert!(err.to_string().contains("prev_proprio"), "{err}");
}

/// A frame added with `observe` (no temporal part, no head) leaves the history exactly as a
/// full `step` on it does: a query after it gets the chunk of a rollout that ran the model at
/// every step, and skipping the frame gives another chunk (so the check can fail).
#[test]
fn observe_adds_a_frame_as_step_does() {
    let mut cfg = tiny_config(Variant::Samtm);
    cfg.policy.head_proprio = true;
    let ck = Checkpoint::init_with_config(cfg, 7, &Device::Cpu).expect("init");
    assert!(ck.config.policy.window >= 2);
    let observe = |seed: f64, histories: &mut [PolicyHistory]| {
        let data = StepData::new(&ck, seed, 1);
        ck.policy
            .observe(&data.input(), histories)
            .expect("observe");
    };
    let mut every = vec![PolicyHistory::new()];
    run_step(&ck, 0.0, 1, &mut every);
    run_step(&ck, 2.0, 1, &mut every);
    let want = run_step(&ck, 4.0, 1, &mut every);

    let mut observed = vec![PolicyHistory::new()];
    run_step(&ck, 0.0, 1, &mut observed);
    observe(2.0, &mut observed);
    let got = run_step(&ck, 4.0, 1, &mut observed);
    let diff = common::max_abs_diff(&got, &want);
    assert!(
        diff < 1e-5,
        "observed frame differs from a stepped one by {diff}"
    );

    let mut skipped = vec![PolicyHistory::new()];
    run_step(&ck, 0.0, 1, &mut skipped);
    let other = run_step(&ck, 4.0, 1, &mut skipped);
    let gap = common::max_abs_diff(&other, &want);
    assert!(
        gap > 1e-3,
        "skipping the frame changes nothing ({gap}): the test cannot fail"
    );
}
