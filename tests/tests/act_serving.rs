//! Issue 13: a LeRobot ACT folder served by a real `samtm-service` process, unchanged, gives
//! LeRobot's own `select_action` outputs over shared memory: with temporal ensembling
//! (`temporal_ensemble_coeff`, the model every step) and with chunk execution
//! (`n_action_steps` < chunk: the model every n steps, the queue's rows between), within 1e-4.
//! The folders and LeRobot's outputs come from tools/lerobot/make_act_parity.py, made at test
//! time by scripts/test.d/70-lerobot-parity.sh (`SAMTM_ACT_PARITY_DIR`); without it this test
//! says so and checks nothing.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::path::{Path, PathBuf};

use candle_core::Device;
use samtm_client::{EpisodeOptions, Observation, View};
use samtm_models::act::ActConfig;
use samtm_service::act_engine::role_of_camera;
use samtm_tests::{connect, unique_domain, ServiceProcess};

const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");
const TOLERANCE: f32 = 1e-4;

fn fixtures() -> Option<Vec<PathBuf>> {
    let root = PathBuf::from(std::env::var_os("SAMTM_ACT_PARITY_DIR")?);
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.join("parity.safetensors").exists() && p.join("policy_preprocessor.json").exists()
        })
        .collect();
    dirs.sort();
    assert!(!dirs.is_empty(), "no fixtures under {}", root.display());
    Some(dirs)
}

fn serve_and_compare(dir: &Path) -> f32 {
    let config = ActConfig::load(dir).unwrap();
    let fx = candle_core::safetensors::load(dir.join("parity.safetensors"), &Device::Cpu).unwrap();
    let state = fx["state"].to_vec2::<f32>().unwrap();
    let actions = fx["actions"].to_vec2::<f32>().unwrap();
    let images: Vec<Vec<u8>> = config
        .cameras
        .iter()
        .map(|c| {
            fx[&format!("images.{}", c.name())]
                .flatten_all()
                .unwrap()
                .to_vec1::<u8>()
                .unwrap()
        })
        .collect();
    // The wire order: external cameras first, each role in the config's order.
    let mut order: Vec<usize> = (0..config.cameras.len()).collect();
    order.sort_by_key(|&i| role_of_camera(config.cameras[i].name()) as u32);

    let domain = unique_domain("act");
    let _service = ServiceProcess::spawn_with(SERVICE, dir, &domain, "act", &[]);
    let mut client = connect(&domain, "act").unwrap();
    client.start_episode(EpisodeOptions::default());
    let mut worst = 0f32;
    for (t, (s, want)) in state.iter().zip(&actions).enumerate() {
        let views: Vec<View> = order
            .iter()
            .map(|&i| {
                let c = &config.cameras[i];
                let n = c.height * c.width * 3;
                View {
                    role: role_of_camera(c.name()),
                    width: c.width as u32,
                    height: c.height as u32,
                    rgb: &images[i][t * n..(t + 1) * n],
                    segmentation: None,
                }
            })
            .collect();
        let obs = Observation {
            views: &views,
            proprio: s,
            task: Default::default(),
            want_tracks: false,
        };
        let r = client.step(&obs).unwrap();
        let expect_query = match config.temporal_ensemble_coeff {
            Some(_) => true,
            None => t % config.n_action_steps == 0,
        };
        assert_eq!(r.model_ran, expect_query, "{}: step {t}", dir.display());
        for (a, b) in r.action.iter().zip(want) {
            worst = worst.max((a - b).abs());
        }
    }
    println!(
        "{}: {} steps served, max |served - LeRobot select_action| = {worst:.2e}",
        dir.display(),
        state.len()
    );
    worst
}

#[test]
fn served_act_actions_equal_lerobot_select_action() {
    let Some(dirs) = fixtures() else {
        println!("SAMTM_ACT_PARITY_DIR not set: served ACT parity not checked here (scripts/test.d/70-lerobot-parity.sh runs it)");
        return;
    };
    for dir in dirs {
        let worst = serve_and_compare(&dir);
        assert!(
            worst < TOLERANCE,
            "{}: {worst} >= {TOLERANCE}",
            dir.display()
        );
    }
}
