//! Helpers shared by the golden tests: fixture loading and comparisons.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, IndexOp, Tensor};
use samtm_models::{
    is_ignorable_atm_key, PlannerConfig, PolicyConfig, PolicyHistory, PolicyStepInput,
    PolicyWindowInput, TrackPlanner, TrackPolicy, WeightFile,
};

pub const TOL: f32 = 1e-4;

pub fn fixture_dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("fixtures")
        .join(case)
}

#[derive(Debug)]
pub struct Spec {
    pub planner: PlannerConfig,
    pub policy: Option<PolicyConfig>,
}

pub fn spec(dir: &Path) -> Spec {
    let text = std::fs::read_to_string(dir.join("spec.json")).expect("spec.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("spec json");
    let planner = serde_json::from_value(v["planner"].clone()).expect("planner spec");
    let policy = v
        .get("policy")
        .map(|p| serde_json::from_value(p.clone()).expect("policy spec"));
    Spec { planner, policy }
}

pub fn io(dir: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir.join("io.safetensors"), &Device::Cpu).expect("io")
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    (a - b)
        .expect("sub")
        .abs()
        .expect("abs")
        .flatten_all()
        .expect("flat")
        .max(0)
        .expect("max")
        .to_scalar::<f32>()
        .expect("scalar")
}

pub fn assert_close(what: &str, got: &Tensor, want: &Tensor) {
    let d = max_abs_diff(got, want);
    eprintln!("{what}: max abs diff {d:.3e}");
    assert!(d <= TOL, "{what}: max abs diff {d} > {TOL}");
}

/// Loads the planner (`track.*`) and policy of a policy fixture from one weight file.
pub fn load_policy_case(dir: &Path) -> (Spec, TrackPlanner, TrackPolicy) {
    let spec = spec(dir);
    let wf = WeightFile::open(&dir.join("weights.safetensors"), &Device::Cpu).expect("open");
    let pcfg = spec.planner.clone();
    let planner = wf
        .build(|vb| TrackPlanner::new(&pcfg, vb.pp("track")))
        .expect("planner");
    let qcfg = spec.policy.clone().expect("policy spec");
    let policy = wf.build(|vb| TrackPolicy::new(&qcfg, vb)).expect("policy");
    wf.finish(is_ignorable_atm_key).expect("no unexpected keys");
    (spec, planner, policy)
}

/// Runs the whole policy case (S steps) through the step path and compares tracks and
/// actions at every step, then the window forward over the last W steps.
pub fn check_policy_case(case: &str) {
    let dir = fixture_dir(case);
    let (_spec, planner, policy) = load_policy_case(&dir);
    check_policy_io(case, &planner, &policy, &io(&dir));
}

/// Compares the step path (every step) and the window forward against a policy-case io file.
pub fn check_policy_io(
    case: &str,
    planner: &TrackPlanner,
    policy: &TrackPolicy,
    io: &HashMap<String, Tensor>,
) {
    let cfg = policy.config().clone();
    let task = &io["task"];
    let steps = io["actions"].dim(0).expect("steps");
    let b = task.dim(0).expect("batch");
    let v = cfg.num_views;
    let mut histories = vec![PolicyHistory::new(); b];
    for s in 0..steps {
        let images: Vec<Tensor> = (0..v)
            .map(|i| io[&format!("images_v{i}")].i(s).expect("img"))
            .collect();
        let mut tracks = Vec::new();
        for (i, img) in images.iter().enumerate() {
            let out = planner
                .forward(img, &io[&format!("points_v{i}")], task, false, false)
                .expect("planner");
            assert_close(
                &format!("{case} step {s} tracks_v{i}"),
                &out.tracks,
                &io[&format!("tracks_v{i}")].i(s).expect("tracks"),
            );
            tracks.push(out.tracks);
        }
        let proprio: Vec<Tensor> = (0..cfg.proprio_dims.len())
            .map(|g| io[&format!("proprio_{g}")].i(s).expect("proprio"))
            .collect();
        let input = PolicyStepInput {
            images: &images,
            tracks: &tracks,
            proprio: &proprio,
            task,
        };
        // The reference is ATM's inference, which clamps to [-1, 1]; samtm's step does not
        // (the service clamps to the action space after de-normalising).
        let actions = policy
            .step(&input, &mut histories)
            .and_then(|a| Ok(a.clamp(-1f32, 1f32)?))
            .expect("step");
        assert_close(
            &format!("{case} step {s} actions"),
            &actions,
            &io["actions"].i(s).expect("actions"),
        );
        let expect_len = (s + 1).min(cfg.window);
        assert!(histories.iter().all(|h| h.len() == expect_len));
    }
    // Window forward over the last W steps: (S, B, ...) -> (B, W, ...).
    let w = io["actions_window"].dim(1).expect("w");
    let win = |t: &Tensor| -> Tensor {
        t.narrow(0, steps - w, w)
            .expect("narrow")
            .transpose(0, 1)
            .expect("t")
            .contiguous()
            .expect("c")
    };
    let images: Vec<Tensor> = (0..v).map(|i| win(&io[&format!("images_v{i}")])).collect();
    let tracks: Vec<Tensor> = (0..v).map(|i| win(&io[&format!("tracks_v{i}")])).collect();
    let proprio: Vec<Tensor> = (0..cfg.proprio_dims.len())
        .map(|g| win(&io[&format!("proprio_{g}")]))
        .collect();
    let out = policy
        .forward_window(
            &PolicyWindowInput {
                images: &images,
                tracks: &tracks,
                proprio: &proprio,
                prev_proprio: &[],
                task,
            },
            false,
        )
        .expect("window");
    assert_close(
        &format!("{case} actions_window"),
        &out,
        &io["actions_window"],
    );
}
