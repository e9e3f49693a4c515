//! Issue 13: a LeRobot ACT folder served by a real `samtm-service` process, unchanged, gives
//! LeRobot's own `select_action` outputs over shared memory: with temporal ensembling
//! (`temporal_ensemble_coeff`, the model every step) and with chunk execution
//! (`n_action_steps` < chunk: the model every n steps, the queue's rows between), within 1e-4.
//! The folders and LeRobot's outputs come from tools/lerobot/make_act_parity.py, made at test
//! time by scripts/test.d/70-lerobot-parity.sh (`SAMTM_ACT_PARITY_DIR`), which runs the
//! ignored parity test; the other tests here need no Python.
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
#[ignore = "needs LeRobot's fixtures: scripts/test.d/70-lerobot-parity.sh runs it with SAMTM_ACT_PARITY_DIR"]
fn served_act_actions_equal_lerobot_select_action() {
    let dirs = fixtures()
        .expect("SAMTM_ACT_PARITY_DIR is not set (scripts/test.d/70-lerobot-parity.sh sets it)");
    for dir in dirs {
        let worst = serve_and_compare(&dir);
        assert!(
            worst < TOLERANCE,
            "{}: {worst} >= {TOLERANCE}",
            dir.display()
        );
    }
}

/// Two cameras of different sizes (the wrist one first in the config), chunk 100 executed 25
/// steps at a time.
const UNTRAINED_CONFIG: &str = r#"{
      "type": "act", "n_obs_steps": 1,
      "input_features": {
        "observation.images.wrist": {"type": "VISUAL", "shape": [3, 48, 64]},
        "observation.images.top": {"type": "VISUAL", "shape": [3, 64, 80]},
        "observation.state": {"type": "STATE", "shape": [5]}
      },
      "output_features": {"action": {"type": "ACTION", "shape": [4]}},
      "chunk_size": 100, "n_action_steps": 25,
      "normalization_mapping": {"VISUAL": "MEAN_STD", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
      "vision_backbone": "resnet18", "pretrained_backbone_weights": null,
      "replace_final_stride_with_dilation": false, "pre_norm": true,
      "dim_model": 16, "n_heads": 2, "dim_feedforward": 32, "feedforward_activation": "gelu",
      "n_encoder_layers": 1, "n_decoder_layers": 1, "use_vae": true, "latent_dim": 4,
      "temporal_ensemble_coeff": null
    }"#;

/// An untrained LeRobot-format folder (written by samtm, no Python needed) served by a real
/// process: two cameras of different sizes and roles, LeRobot's default chunk of 100 with
/// `n_action_steps` 25, so the model runs every 25 steps and the steps between take the
/// newest chunk's rows; views in the wrong order are refused with a message naming the role.
#[test]
fn an_act_folder_is_served_with_chunk_execution_and_checked_views() {
    let config = UNTRAINED_CONFIG;
    let dir = tempfile::tempdir().unwrap();
    samtm_models::act::ActPolicy::write_untrained(dir.path(), config, 9).unwrap();
    let domain = unique_domain("actu");
    let _service = ServiceProcess::spawn_with(SERVICE, dir.path(), &domain, "actu", &[]);
    let mut client = connect(&domain, "actu").unwrap();
    let top = vec![90u8; 64 * 80 * 3];
    let wrist = vec![160u8; 48 * 64 * 3];
    let view = |role, width, height, rgb| View {
        role,
        width,
        height,
        rgb,
        segmentation: None,
    };
    let external_first = [
        view(samtm_shm_schemas::ViewRole::External, 80, 64, &top[..]),
        view(samtm_shm_schemas::ViewRole::Wrist, 64, 48, &wrist[..]),
    ];
    let wrist_first = [external_first[1], external_first[0]];
    let state = [0.1f32, -0.2, 0.3, 0.0, 0.5];
    fn obs<'a>(views: &'a [View<'a>], proprio: &'a [f32]) -> Observation<'a> {
        Observation {
            views,
            proprio,
            task: Default::default(),
            want_tracks: false,
        }
    }
    client.start_episode(EpisodeOptions::default());
    let mut chunk0 = Vec::new();
    for t in 0..30 {
        let r = client.step(&obs(&external_first, &state)).unwrap();
        assert_eq!(r.model_ran, t % 25 == 0, "step {t}");
        assert_eq!(r.chunk_len, 100);
        assert!(r.action.iter().all(|v| v.is_finite()));
        if t == 0 {
            chunk0 = r.chunk.clone();
        }
        if t < 25 {
            // Chunk execution: step t takes row t of the chunk predicted at step 0.
            assert_eq!(r.action, chunk0[t * 4..(t + 1) * 4], "step {t}");
        }
    }
    client.start_episode(EpisodeOptions::default());
    let err = client
        .step(&obs(&wrist_first, &state))
        .unwrap_err()
        .to_string();
    assert!(err.contains("Wrist") && err.contains("External"), "{err}");
}

/// LeRobot folders in a model repository (`serve --models`): a client picks one by name and
/// gets that policy's chunks.
#[test]
fn act_folders_are_served_from_a_model_repository() {
    let root = tempfile::tempdir().unwrap();
    for (name, seed) in [("act_a", 1), ("act_b", 2)] {
        samtm_models::act::ActPolicy::write_untrained(
            &root.path().join(name),
            UNTRAINED_CONFIG,
            seed,
        )
        .unwrap();
    }
    let domain = unique_domain("actr");
    let _service =
        ServiceProcess::spawn_serving(SERVICE, "--models", root.path(), &domain, "actr", &[]);
    let top = vec![90u8; 64 * 80 * 3];
    let wrist = vec![160u8; 48 * 64 * 3];
    let views = [
        View {
            role: samtm_shm_schemas::ViewRole::External,
            width: 80,
            height: 64,
            rgb: &top,
            segmentation: None,
        },
        View {
            role: samtm_shm_schemas::ViewRole::Wrist,
            width: 64,
            height: 48,
            rgb: &wrist,
            segmentation: None,
        },
    ];
    let state = [0.1f32, -0.2, 0.3, 0.0, 0.5];
    let obs = Observation {
        views: &views,
        proprio: &state,
        task: Default::default(),
        want_tracks: false,
    };
    let mut chunks = Vec::new();
    for name in ["act_a", "act_b", "act_a"] {
        let mut client = connect(&domain, "actr").unwrap();
        client.start_episode(EpisodeOptions {
            model: samtm_client::ModelName::new(name),
            ..Default::default()
        });
        chunks.push(client.step(&obs).unwrap().chunk);
    }
    assert_eq!(chunks[0], chunks[2], "the same model gives the same chunk");
    assert_ne!(
        chunks[0], chunks[1],
        "two models, one chunk: the name was not honoured"
    );
}
