//! The learning test: on the synthetic circling-squares task, the planner's validation track
//! error must end below half of the "points stand still" baseline, and the policy's validation
//! action MSE below half of the "mean action" baseline. Also checks that `--resume` continues a
//! run and that the outputs (checkpoint, loss plot) are written.

#![allow(clippy::unwrap_used)]

mod common;

use samtm_models::{Checkpoint, Variant};
use samtm_train::augment::AugmentConfig;
use samtm_train::planner::{score_planner, train_planner, PlannerArgs};
use samtm_train::policy::{train_policy, PolicyArgs};
use samtm_train::train_loop::{LoopConfig, RunOptions};

const QUIET: RunOptions = RunOptions {
    resume: false,
    quiet: true,
    stop_at: None,
    extend_to: None,
    shards: 0,
};

fn loop_cfg(steps: u64, lr: f64) -> LoopConfig {
    LoopConfig {
        steps,
        lr,
        warmup_steps: 20,
        weight_decay: 1e-4,
        clip_norm: 10.0,
        log_every: 10,
        val_every: 0,
        checkpoint_every: 100,
        seed: 7,
    }
}

/// Trains a tiny policy on the first 12 demos of `data` (2 held out) and returns the report
/// with its validation action MSE and the mean-action baseline.
fn train_small_policy(
    data: &std::path::Path,
    planner_dir: &std::path::Path,
    out: &std::path::Path,
    variant: Variant,
    steps: u64,
    label: &str,
) -> (samtm_train::policy::PolicyReport, f64, f64) {
    let mut qa = PolicyArgs::new(
        data.to_path_buf(),
        planner_dir.to_path_buf(),
        variant,
        loop_cfg(steps, 3e-3),
    );
    qa.demos = Some(12);
    qa.batch = 8;
    qa.window = 4;
    qa.augment = AugmentConfig::off();
    let started = std::time::Instant::now();
    let report = train_policy(qa, out, QUIET).unwrap();
    let mse = report.val_action_mse.unwrap();
    let base = report.val_mean_action_mse.unwrap();
    eprintln!(
        "{label}: val action MSE {mse:.6}, mean-action baseline {base:.6} ({:.0} s)",
        started.elapsed().as_secs_f64()
    );
    (report, mse, base)
}

#[test]
fn planner_and_policy_learn_the_synthetic_task() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::write_dataset(&data, 14, 1);

    // Planner: 14 episodes, 2 held out for validation.
    let planner_dir = tmp.path().join("planner");
    let mut pa = PlannerArgs::new(data.clone(), common::tiny_config(), loop_cfg(800, 2e-3));
    pa.batch = 16;
    pa.val_fraction = 0.15;
    pa.augment = AugmentConfig::off();
    let started = std::time::Instant::now();
    let report = train_planner(pa, &planner_dir, QUIET).unwrap();
    let track = report.val_track_mse.unwrap();
    let still = report.val_still_mse.unwrap();
    eprintln!(
        "planner: val track MSE {track:.6}, still baseline {still:.6} ({:.0} s)",
        started.elapsed().as_secs_f64()
    );
    assert!(
        track < 0.5 * still,
        "track MSE {track} not below half of {still}"
    );
    assert!(planner_dir.join("config.json").is_file());
    assert!(planner_dir.join("planner.safetensors").is_file());
    assert!(planner_dir.join("loss.png").is_file());

    // Scoring the folder afterwards repeats the run's final validation (same split and seeds)
    // and reports the per-group figures.
    let scored = score_planner(&planner_dir, None, None).unwrap();
    let rescored = scored.part("track_mse").unwrap();
    assert!(
        (rescored - track).abs() <= 1e-6 * track.max(1e-12),
        "score {rescored} vs the run's {track}"
    );
    assert!(scored
        .parts
        .iter()
        .any(|p| p.0.starts_with("group_displacement_mse:")));

    // Policy (samtm variant, frozen planner): the first 12 demos, 2 held out.
    let policy_dir = tmp.path().join("policy");
    let (_, mse, base) = train_small_policy(
        &data,
        &planner_dir,
        &policy_dir,
        Variant::Samtm,
        120,
        "policy",
    );
    assert!(
        mse < 0.5 * base,
        "action MSE {mse} not below half of {base}"
    );
    // A policy run is not a planner run: refused, naming what the folder holds.
    let err = score_planner(&policy_dir, None, None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("policy run"), "{err}");

    // The same with the head reading the proprio and its change, both BatchNorms (the head's
    // tracks, the spatial token) and three cached query samplings per frame (one drawn per
    // step): it learns too, and the checkpoint says so.
    let hp_dir = tmp.path().join("policy-hp");
    let mut qa = PolicyArgs::new(
        data.clone(),
        planner_dir.clone(),
        Variant::Samtm,
        loop_cfg(120, 3e-3),
    );
    qa.demos = Some(12);
    qa.batch = 8;
    qa.window = 4;
    qa.augment = AugmentConfig::off();
    qa.head_proprio = true;
    qa.track_samplings = 3;
    qa.head_track_norm = true;
    qa.spatial_token_norm = true;
    let report = train_policy(qa, &hp_dir, QUIET).unwrap();
    let (mse_hp, base_hp) = (
        report.val_action_mse.unwrap(),
        report.val_mean_action_mse.unwrap(),
    );
    eprintln!(
        "policy (head_proprio, 3 samplings): val action MSE {mse_hp:.6}, baseline {base_hp:.6}"
    );
    assert!(
        mse_hp < 0.5 * base_hp,
        "action MSE {mse_hp} not below half of {base_hp}"
    );
    let hp = Checkpoint::load(&hp_dir, &candle_core::Device::Cpu).unwrap();
    let p = &hp.config.policy;
    assert!(p.head_proprio && p.head_track_norm && p.spatial_token_norm);

    // The result is a complete checkpoint with the statistics of the training demos.
    let ckpt = Checkpoint::load(&policy_dir, &candle_core::Device::Cpu).unwrap();
    assert_eq!(ckpt.config.variant, Variant::Samtm);
    assert_eq!(ckpt.config.policy.chunk, 4);
    let stats = &ckpt.config.normalization.actions;
    assert!(stats.std.iter().all(|s| *s > 0.05), "{stats:?}");
    assert!(stats.mean.iter().any(|m| *m != 0.0), "{stats:?}");
}

#[test]
fn resume_continues_exactly_where_the_run_stopped() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::write_dataset(&data, 4, 2);
    let args = || {
        let mut cfg = loop_cfg(12, 1e-3);
        cfg.checkpoint_every = 6;
        cfg.log_every = 3;
        let mut config = common::tiny_config();
        // No in-graph randomness (candle's CPU generator cannot be seeded): with data order,
        // augmentation, initial weights, optimiser and RNG restored, the runs must agree exactly.
        config.planner.mask_ratio = 0.0;
        let mut a = PlannerArgs::new(data.clone(), config, cfg);
        a.batch = 4;
        a.val_fraction = 0.3;
        a.augment = AugmentConfig::default();
        a
    };
    let quiet = RunOptions {
        quiet: true,
        ..RunOptions::default()
    };

    let full_dir = tmp.path().join("full");
    let full = train_planner(args(), &full_dir, quiet).unwrap();
    assert_eq!(full.run.steps, 12);

    // Interrupted after the snapshot at step 6, then resumed with different arguments: the
    // stored ones win.
    let part_dir = tmp.path().join("part");
    let first = RunOptions {
        stop_at: Some(6),
        ..quiet
    };
    assert_eq!(
        train_planner(args(), &part_dir, first).unwrap().run.steps,
        6
    );
    let mut other = args();
    other.train.steps = 999;
    other.batch = 2;
    let resume = RunOptions {
        resume: true,
        ..quiet
    };
    let resumed = train_planner(other, &part_dir, resume).unwrap();
    assert_eq!(resumed.run.steps, 12);
    let losses = |h: &samtm_train::history::History| -> Vec<(u64, f64)> {
        h.train.iter().map(|p| (p.step, p.loss)).collect()
    };
    assert_eq!(losses(&full.run.history), losses(&resumed.run.history));
    assert_eq!(full.val_track_mse, resumed.val_track_mse);
    assert!(part_dir.join("training/latest").is_file());

    // --extend-to continues the finished run past its own steps; fewer steps are refused.
    let fewer = RunOptions {
        resume: true,
        extend_to: Some(6),
        ..quiet
    };
    assert!(train_planner(args(), &part_dir, fewer).is_err());
    let longer = RunOptions {
        resume: true,
        extend_to: Some(18),
        ..quiet
    };
    let extended = train_planner(args(), &part_dir, longer).unwrap();
    assert_eq!(extended.run.steps, 18);
    let trained: Vec<u64> = extended.run.history.train.iter().map(|p| p.step).collect();
    assert!(
        trained.iter().any(|&s| s > 12) && trained.contains(&12),
        "the extended run's history {trained:?} continues the stored one"
    );
}

/// Issue 12 item 8: with proprio = (0, 0, phase) the action (square 1's next displacement) is
/// visible in the images only, so a vision-blind policy can do no better than the mean action
/// (the baseline below). BC (no tracks) must beat half of it: the policy reads its images.
#[test]
fn bc_learns_an_action_that_only_the_images_show() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::write_dataset_with(&data, 14, 3, &common::Spec::tiny_blind_proprio());

    // BC runs no planner, but `train_policy` takes the views and dimensions from a planner
    // folder: one step of planner training writes one.
    let planner_dir = tmp.path().join("planner");
    let mut pa = PlannerArgs::new(data.clone(), common::tiny_config(), loop_cfg(1, 1e-3));
    pa.batch = 2;
    pa.val_fraction = 0.15;
    train_planner(pa, &planner_dir, QUIET).unwrap();

    let policy_dir = tmp.path().join("policy");
    let (report, mse, base) = train_small_policy(
        &data,
        &planner_dir,
        &policy_dir,
        Variant::Bc,
        300,
        "bc, images only",
    );
    assert!(
        mse < 0.5 * base,
        "action MSE {mse} not below half of {base}: the policy does not use its images"
    );
    // The validation figure that says so without a baseline: with another window's images the
    // same policy does much worse.
    let swapped = report.val_swapped_images_mse.unwrap();
    eprintln!("bc, images only: with another window's images {swapped:.6}");
    assert!(
        swapped > 2.0 * mse,
        "swapped-images MSE {swapped} not above twice {mse}"
    );
}

/// Issue 12, item 8: a task where only the tracks carry the action. Each episode's squares
/// circle at a speed and direction of their own, the proprio does not show square 1 and the
/// policy sees one frame (window 1), so neither images nor proprio say where square 1 goes
/// next; its future track does. The track-guided policy, given the ground-truth tracks of its
/// query points (`oracle_tracks`: what a perfect planner predicts), must beat BC (tracks zeroed,
/// otherwise the same) by a clear margin, and must get worse when its tracks are taken from
/// other windows.
#[test]
fn the_track_guided_policy_uses_tracks_that_carry_the_action() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::write_dataset_with(&data, 40, 4, &common::Spec::tiny_tracks_carry_the_action());
    // The oracle replaces the planner's tracks, but the checkpoint needs a planner: a short run.
    let planner_dir = tmp.path().join("planner");
    let mut pa = PlannerArgs::new(data.clone(), common::tiny_config(), loop_cfg(20, 2e-3));
    pa.batch = 8;
    pa.augment = AugmentConfig::off();
    train_planner(pa, &planner_dir, QUIET).unwrap();

    let run = |variant: Variant, label: &str| {
        let mut qa = PolicyArgs::new(
            data.clone(),
            planner_dir.clone(),
            variant,
            loop_cfg(300, 3e-3),
        );
        qa.demos = Some(34);
        qa.val_episodes = 6;
        qa.batch = 16;
        qa.window = 1;
        qa.augment = AugmentConfig::off();
        qa.oracle_tracks = true;
        let report = train_policy(qa, &tmp.path().join(label), QUIET).unwrap();
        let (mse, base) = (
            report.val_action_mse.unwrap(),
            report.val_mean_action_mse.unwrap(),
        );
        eprintln!(
            "{label}: val action MSE {mse:.5}, mean-action baseline {base:.5}, tracks from other windows {:?}",
            report.val_swapped_tracks_mse
        );
        (mse, base, report.val_swapped_tracks_mse)
    };
    let (track_guided, base, swapped) = run(Variant::Samtm, "samtm");
    let (bc, _, _) = run(Variant::Bc, "bc");
    assert!(
        track_guided < 0.5 * bc,
        "track-guided {track_guided} not below half of BC's {bc} (baseline {base})"
    );
    let swapped = swapped.unwrap();
    assert!(
        swapped > 2.0 * track_guided,
        "with other windows' tracks {swapped} vs its own {track_guided}: the tracks are not read"
    );
}

/// The pseudo-label tests' SAMTM policy: 20 demos, the next 4 held out, windows of 1.
fn pseudo_label_args(
    data: &std::path::Path,
    planner_dir: &std::path::Path,
    steps: u64,
    batch: usize,
) -> PolicyArgs {
    let mut qa = PolicyArgs::new(
        data.to_path_buf(),
        planner_dir.to_path_buf(),
        Variant::Samtm,
        loop_cfg(steps, 3e-3),
    );
    qa.demos = Some(20);
    qa.val_episodes = 4;
    qa.batch = batch;
    qa.window = 1;
    qa.augment = AugmentConfig::off();
    qa
}

/// Pseudo-labels: an inverse model (a track-guided policy trained on the true tracks of 20
/// demos, `oracle_tracks`) labels the other episodes. On episodes that recorded actions the
/// labels must be as close to them as the model's validation error says (the model's actions
/// at the right steps, in raw units); on action-free videos a run trains on
/// them as well. An inverse model trained on the planner's tracks, or on other demos, is
/// refused with an error that says so.
#[test]
fn pseudo_labels_infer_the_videos_actions() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::Spec {
        action_offset: 3.0,
        ..common::Spec::tiny_tracks_carry_the_action()
    };
    let (labelled, videos) = (tmp.path().join("labelled"), tmp.path().join("videos"));
    common::write_dataset_with(&labelled, 34, 4, &spec);
    common::write_dataset_labelled(&videos, 34, 24, 4, &spec);
    let planner_dir = tmp.path().join("planner");
    let mut pa = PlannerArgs::new(labelled.clone(), common::tiny_config(), loop_cfg(20, 2e-3));
    pa.batch = 8;
    pa.augment = AugmentConfig::off();
    train_planner(pa, &planner_dir, QUIET).unwrap();
    let args =
        |data: &std::path::Path, steps: u64| pseudo_label_args(data, &planner_dir, steps, 16);
    let idm = tmp.path().join("idm");
    let mut qa = args(&labelled, 300);
    qa.oracle_tracks = true;
    let idm_report = train_policy(qa, &idm, QUIET).unwrap();
    let base = idm_report.val_mean_action_mse.unwrap();

    // 10 labelled episodes after the demos and the validation ones: labels against truth.
    let mut qa = args(&labelled, 10);
    qa.pseudo_labels = Some(idm.clone());
    let report = train_policy(qa, &tmp.path().join("pl"), QUIET).unwrap();
    let label_mse = report.pseudo_label_mse.unwrap();
    eprintln!(
        "pseudo-labels: MSE {label_mse:.5} against the recorded actions, mean-action baseline {base:.5}, inverse model's validation {:?}",
        idm_report.val_action_mse
    );
    assert_eq!(report.pseudo_labelled, 10);
    // As good as the inverse model is on its own validation demos (unseen episodes alike),
    // and far better than the mean: misaligned steps or units would be neither.
    let idm_val = idm_report.val_action_mse.unwrap();
    assert!(
        label_mse < 0.5 * base && label_mse < 1.5 * idm_val,
        "pseudo-labels {label_mse}: not below half the mean-action baseline {base} or near \
         the inverse model's validation {idm_val}"
    );

    // Action-free videos (24 labelled: 20 demos, 4 for validation, then 10 videos).
    let mut qa = args(&videos, 10);
    qa.pseudo_labels = Some(idm.clone());
    let report = train_policy(qa, &tmp.path().join("pl-videos"), QUIET).unwrap();
    assert_eq!(report.pseudo_labelled, 10);
    assert_eq!(report.pseudo_label_mse, None);

    // Refusals: not an inverse model, or one of other demos.
    let not_oracle = tmp.path().join("not-oracle");
    train_policy(args(&labelled, 10), &not_oracle, QUIET).unwrap();
    let mut qa = args(&labelled, 10);
    qa.pseudo_labels = Some(not_oracle);
    let err = train_policy(qa, &tmp.path().join("refused1"), QUIET).unwrap_err();
    assert!(err.to_string().contains("planner's tracks"), "{err}");
    let mut qa = args(&labelled, 10);
    qa.demos = Some(15);
    qa.pseudo_labels = Some(idm);
    let err = train_policy(qa, &tmp.path().join("refused2"), QUIET).unwrap_err();
    assert!(err.to_string().contains("trained on episodes"), "{err}");
}

/// Writes a labels file as `ridge_labels.py` does: one F32 (T, A) tensor per episode of
/// `labels`, named by the episode's file stem, and `fitted_on` in the metadata.
fn write_labels_file(
    path: &std::path::Path,
    fitted_on: &[String],
    labels: &[(String, Vec<f32>, usize)],
) {
    let bytes: Vec<Vec<u8>> = labels
        .iter()
        .map(|(_, v, _)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = labels
        .iter()
        .zip(&bytes)
        .map(|((name, v, a), b)| {
            let shape = vec![v.len() / a, *a];
            let view =
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape, b).unwrap();
            (name.clone(), view)
        })
        .collect();
    let meta = std::collections::HashMap::from([(
        "fitted_on".to_string(),
        serde_json::to_string(fitted_on).unwrap(),
    )]);
    safetensors::serialize_to_file(views, Some(meta), path).unwrap();
}

/// Pseudo-labels from a file (an external labeller's, e.g. `ridge_labels.py`): labels equal to
/// the episodes' recorded actions have no error, labels one unit off have exactly the error
/// that offset makes in the run's normalised units, and a file fitted on other demos, without
/// an episode's labels or with the wrong shape is refused with an error that says which.
#[test]
fn pseudo_labels_from_a_file() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::Spec::tiny_tracks_carry_the_action();
    let data = tmp.path().join("labelled");
    common::write_dataset_with(&data, 30, 4, &spec);
    let planner_dir = tmp.path().join("planner");
    let mut pa = PlannerArgs::new(data.clone(), common::tiny_config(), loop_cfg(10, 2e-3));
    pa.batch = 8;
    pa.augment = AugmentConfig::off();
    train_planner(pa, &planner_dir, QUIET).unwrap();
    let mut files: Vec<_> = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    let stem = |p: &std::path::PathBuf| p.file_stem().unwrap().to_string_lossy().into_owned();
    let demos: Vec<String> = files[..20].iter().map(stem).collect();
    let recorded = |p: &std::path::PathBuf| {
        let ep = samtm_dataset::Episode::open(p).unwrap();
        let a = ep.action(0).unwrap().len();
        let v: Vec<f32> = (0..ep.num_steps())
            .flat_map(|t| ep.action(t).unwrap().to_vec())
            .collect();
        (stem(p), v, a)
    };
    // Episodes 24..29: after the 20 demos and the 4 validation ones.
    let truth: Vec<_> = files[24..].iter().map(recorded).collect();
    let run = |name: &str, labels: &std::path::Path| {
        let mut qa = pseudo_label_args(&data, &planner_dir, 10, 8);
        qa.pseudo_labels = Some(labels.to_path_buf());
        train_policy(qa, &tmp.path().join(name), QUIET)
    };

    let exact = tmp.path().join("exact.safetensors");
    write_labels_file(&exact, &demos, &truth);
    let report = run("exact", &exact).unwrap();
    assert_eq!(report.pseudo_labelled, 6);
    assert!(
        report.pseudo_label_mse.unwrap() < 1e-10,
        "{:?}",
        report.pseudo_label_mse
    );

    let off: Vec<_> = truth
        .iter()
        .map(|(n, v, a)| (n.clone(), v.iter().map(|x| x + 1.0).collect(), *a))
        .collect();
    let off_file = tmp.path().join("off.safetensors");
    write_labels_file(&off_file, &demos, &off);
    let report = run("off", &off_file).unwrap();
    let ckpt = Checkpoint::load(&tmp.path().join("off"), &candle_core::Device::Cpu).unwrap();
    let std = &ckpt.config.normalization.actions.std;
    let want = std.iter().map(|s| 1.0 / f64::from(*s).powi(2)).sum::<f64>() / std.len() as f64;
    let got = report.pseudo_label_mse.unwrap();
    assert!(
        (got - want).abs() < 1e-3 * want,
        "MSE {got}, expected {want}"
    );

    let other_demos = tmp.path().join("other.safetensors");
    write_labels_file(&other_demos, &demos[1..], &truth);
    let err = run("refused1", &other_demos).unwrap_err();
    assert!(err.to_string().contains("fitted on"), "{err}");
    let missing = tmp.path().join("missing.safetensors");
    write_labels_file(&missing, &demos, &truth[1..]);
    let err = run("refused2", &missing).unwrap_err();
    assert!(err.to_string().contains("no labels for episode"), "{err}");
    let short: Vec<_> = truth
        .iter()
        .map(|(n, v, a)| (n.clone(), v[*a..].to_vec(), *a))
        .collect();
    let short_file = tmp.path().join("short.safetensors");
    write_labels_file(&short_file, &demos, &short);
    let err = run("refused3", &short_file).unwrap_err();
    assert!(err.to_string().contains("expected F32"), "{err}");
}
