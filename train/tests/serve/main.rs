//! Train-then-serve: a few planner and policy steps on a tiny dataset with the samtm-small
//! layout, then the resulting checkpoint directory is served, unchanged, by a real
//! `samtm-service serve` process and stepped through `samtm-client` over shared memory.
//!
//! `harness = false`: this binary is also the service process. Started as `<self> serve ...`
//! it runs samtm-service's own command line (`samtm_service::cli::main`), so the test needs no
//! binary from another package (cargo only builds and names this package's).

#![allow(clippy::unwrap_used)]

#[path = "../common/mod.rs"]
mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use samtm_client::{Client, ClientConfig, ClientWait, Observation, View, ViewRole};
use samtm_dataset::Episode;
use samtm_models::{CheckpointConfig, Preset, Variant};
use samtm_train::planner::{train_planner, PlannerArgs};
use samtm_train::policy::{train_policy, PolicyArgs};
use samtm_train::train_loop::{LoopConfig, RunOptions};

/// The service child; killed when dropped.
struct Service(Child);

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn loop_cfg() -> LoopConfig {
    LoopConfig {
        steps: 2,
        lr: 1e-4,
        warmup_steps: 1,
        weight_decay: 1e-4,
        clip_norm: 10.0,
        log_every: 1,
        val_every: 0,
        checkpoint_every: 0,
        seed: 3,
    }
}

fn train(root: &Path) -> std::path::PathBuf {
    let data = root.join("data");
    common::write_dataset_with(&data, 3, 5, &common::Spec::pull_cube_tool_like(12));
    let quiet = RunOptions {
        quiet: true,
        ..RunOptions::default()
    };
    let planner_dir = root.join("planner");
    let config = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm);
    let mut pa = PlannerArgs::new(data.clone(), config, loop_cfg());
    pa.batch = 2;
    pa.val_fraction = 0.34;
    pa.max_val_samples = 4;
    train_planner(pa, &planner_dir, quiet).unwrap();

    let policy_dir = root.join("checkpoint");
    let mut qa = PolicyArgs::new(data, planner_dir, Variant::Samtm, loop_cfg());
    qa.demos = Some(2);
    qa.val_episodes = 1;
    qa.batch = 2;
    qa.window = 2;
    qa.max_val_windows = 2;
    train_policy(qa, &policy_dir, quiet).unwrap();
    policy_dir
}

fn serve_and_step(root: &Path, checkpoint: &Path) {
    let domain = format!("trn{}", std::process::id());
    let name = "train-then-serve";
    let child = Command::new(std::env::current_exe().unwrap())
        .arg("serve")
        .arg("--checkpoint")
        .arg(checkpoint)
        .args(["--domain", &domain, "--name", name])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let _service = Service(child);
    let mut client = Client::connect(ClientConfig {
        name: name.to_owned(),
        domain: Some(domain),
        connect_timeout: Duration::from_secs(120),
        request_timeout: Duration::from_secs(30),
        wait: ClientWait::Blocking,
        ..ClientConfig::default()
    })
    .unwrap();

    let cfg = CheckpointConfig::read(checkpoint).unwrap();
    let ep = Episode::open(root.join("data/ep_002.safetensors")).unwrap();
    let (ext, wrist) = (ep.view(0).unwrap(), ep.view(1).unwrap());
    let mut model_runs = 0;
    for t in 0..6 {
        let views = [
            View {
                role: ViewRole::External,
                width: 128,
                height: 128,
                rgb: ext.rgb(t).unwrap(),
                segmentation: Some(ext.seg(t).unwrap()),
            },
            View {
                role: ViewRole::Wrist,
                width: 128,
                height: 128,
                rgb: wrist.rgb(t).unwrap(),
                segmentation: Some(wrist.seg(t).unwrap()),
            },
        ];
        let obs = Observation {
            views: &views,
            proprio: ep.proprio(t).unwrap(),
            task: Default::default(),
            want_tracks: true,
        };
        let served = client.step(&obs).unwrap();
        assert_eq!(served.action.len(), cfg.policy.action_dim);
        assert!(
            served.action.iter().all(|a| a.is_finite()),
            "{:?}",
            served.action
        );
        assert_eq!(served.chunk_len, cfg.chunk);
        if let Some(tracks) = &served.tracks {
            model_runs += 1;
            assert_eq!(tracks.views, 2);
            assert_eq!(tracks.points, cfg.sampling.points_per_view as usize);
            assert_eq!(tracks.len, cfg.planner.horizon);
            assert!(tracks.tracks.iter().all(|v| v.is_finite()));
            // The checkpoint's mask sampling: every external query point lies on a class pixel.
            let seg = ext.seg(t).unwrap();
            for p in tracks.query_points[..2 * tracks.points].chunks_exact(2) {
                let (x, y) = ((p[0] * 128.0) as usize, (p[1] * 128.0) as usize);
                assert_ne!(
                    seg[y.min(127) * 128 + x.min(127)],
                    0,
                    "query {p:?} off the masks"
                );
            }
        }
    }
    assert!(model_runs > 0, "the model never ran");
    client.end_session().unwrap();
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("serve") {
        if let Err(e) = samtm_service::cli::main() {
            eprintln!("samtm-service: {e:#}");
            std::process::exit(1);
        }
        return;
    }
    // `cargo test -- --list` asks the harness for its tests; this one has a single test.
    if args.iter().any(|a| a == "--list") {
        println!("train_then_serve: test");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let started = std::time::Instant::now();
    let checkpoint = train(tmp.path());
    eprintln!("trained in {:.1} s", started.elapsed().as_secs_f64());
    serve_and_step(tmp.path(), &checkpoint);
    println!(
        "test train_then_serve ... ok ({:.1} s)",
        started.elapsed().as_secs_f64()
    );
}
