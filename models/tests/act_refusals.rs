//! Issue 13: a LeRobot ACT folder with a bad or missing file is refused with an error that
//! names the file and the key. The folders are untrained ones samtm writes in LeRobot's
//! current format (`ActPolicy::write_untrained`), then broken one way each.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::path::Path;

use candle_core::{Device, Tensor};
use samtm_models::act::{ActImage, ActObservation, ActPolicy, UNTRAINED_PRE_STATS};

const CONFIG: &str = r#"{
  "type": "act", "n_obs_steps": 1,
  "input_features": {
    "observation.images.top": {"type": "VISUAL", "shape": [3, 64, 64]},
    "observation.state": {"type": "STATE", "shape": [4]}
  },
  "output_features": {"action": {"type": "ACTION", "shape": [3]}},
  "chunk_size": 5, "n_action_steps": 5,
  "normalization_mapping": {"VISUAL": "MEAN_STD", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
  "vision_backbone": "resnet18", "pretrained_backbone_weights": null,
  "replace_final_stride_with_dilation": false, "pre_norm": false,
  "dim_model": 16, "n_heads": 2, "dim_feedforward": 32, "feedforward_activation": "relu",
  "n_encoder_layers": 1, "n_decoder_layers": 1, "use_vae": true, "latent_dim": 4,
  "n_vae_encoder_layers": 1, "temporal_ensemble_coeff": null, "dropout": 0.1
}"#;

fn folder() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    ActPolicy::write_untrained(dir.path(), CONFIG, 3).unwrap();
    dir
}

fn refusal(dir: &Path) -> String {
    match ActPolicy::load(dir, &Device::Cpu) {
        Ok(_) => panic!("{} was accepted", dir.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_names(msg: &str, file: &str, key: &str) {
    assert!(msg.contains(file), "`{msg}` does not name the file {file}");
    assert!(msg.contains(key), "`{msg}` does not name the key {key}");
}

/// Rewrites a safetensors file without `drop`, or with `reshape` replacing a tensor.
fn rewrite(path: &Path, drop: &str, replace: Option<Tensor>) {
    let mut map = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
    match replace {
        Some(t) => {
            map.insert(drop.to_owned(), t);
        }
        None => {
            assert!(
                map.remove(drop).is_some(),
                "{drop} not in {}",
                path.display()
            );
        }
    }
    candle_core::safetensors::save(&map, path).unwrap();
}

#[test]
fn an_untrained_folder_loads_and_predicts() {
    let dir = folder();
    let policy = ActPolicy::load(dir.path(), &Device::Cpu).unwrap();
    let rgb = vec![100u8; 64 * 64 * 3];
    let images = [ActImage {
        rgb: &rgb,
        height: 64,
        width: 64,
    }];
    let obs = [ActObservation {
        images: &images,
        state: &[0.1, 0.2, 0.3, 0.4],
        env_state: &[],
    }];
    let mut out = Vec::new();
    policy.predict_chunks(&obs, &mut out).unwrap();
    assert_eq!(out.len(), 5 * 3);
    assert!(out.iter().all(|v| v.is_finite()));
    // A wrong-sized image is a typed error, not a panic.
    let small = [ActImage {
        rgb: &rgb[..10],
        height: 64,
        width: 64,
    }];
    let bad = [ActObservation {
        images: &small,
        ..obs[0]
    }];
    assert!(policy.predict_chunks(&bad, &mut out).is_err());
    // An empty batch gives no chunks, not a panic.
    policy.predict_chunks(&[], &mut out).unwrap();
    assert!(out.is_empty());
}

#[test]
fn missing_files_are_named() {
    for file in [
        "model.safetensors",
        "config.json",
        "policy_postprocessor.json",
        UNTRAINED_PRE_STATS,
    ] {
        let dir = folder();
        std::fs::remove_file(dir.path().join(file)).unwrap();
        let msg = refusal(dir.path());
        assert!(msg.contains(file), "removing {file}: `{msg}`");
    }
}

#[test]
fn a_missing_or_misshapen_weight_names_its_key() {
    let dir = folder();
    let weights = dir.path().join("model.safetensors");
    rewrite(&weights, "model.decoder.layers.0.norm2.weight", None);
    assert_names(
        &refusal(dir.path()),
        "model.safetensors",
        "model.decoder.layers.0.norm2.weight",
    );

    let dir = folder();
    let weights = dir.path().join("model.safetensors");
    let wrong = Tensor::zeros((7, 16), candle_core::DType::F32, &Device::Cpu).unwrap();
    rewrite(&weights, "model.action_head.weight", Some(wrong));
    assert_names(
        &refusal(dir.path()),
        "model.safetensors",
        "model.action_head.weight",
    );

    let dir = folder();
    std::fs::write(
        dir.path().join("model.safetensors"),
        b"not a safetensors file",
    )
    .unwrap();
    assert!(refusal(dir.path()).contains("model.safetensors"));
}

#[test]
fn missing_statistics_name_the_file_and_key() {
    let dir = folder();
    rewrite(
        &dir.path().join(UNTRAINED_PRE_STATS),
        "observation.state.std",
        None,
    );
    assert_names(
        &refusal(dir.path()),
        UNTRAINED_PRE_STATS,
        "observation.state.std",
    );

    let dir = folder();
    let wrong = Tensor::zeros(9, candle_core::DType::F32, &Device::Cpu).unwrap();
    rewrite(
        &dir.path().join(UNTRAINED_PRE_STATS),
        "observation.state.mean",
        Some(wrong),
    );
    assert_names(
        &refusal(dir.path()),
        UNTRAINED_PRE_STATS,
        "observation.state.mean",
    );
}

#[test]
fn bad_config_values_name_their_key() {
    for (from, to, key) in [
        ("\"resnet18\"", "\"resnet50\"", "vision_backbone"),
        ("\"relu\"", "\"glu\"", "feedforward_activation"),
        ("\"n_heads\": 2", "\"n_heads\": 3", "n_heads"),
        (
            "\"n_action_steps\": 5",
            "\"n_action_steps\": 9",
            "n_action_steps",
        ),
        ("\"type\": \"act\"", "\"type\": \"diffusion\"", "type"),
        (
            "[3, 64, 64]",
            "[64, 64]",
            "input_features.observation.images.top.shape",
        ),
    ] {
        let dir = folder();
        let text = CONFIG.replace(from, to);
        assert_ne!(text, CONFIG);
        std::fs::write(dir.path().join("config.json"), text).unwrap();
        assert_names(&refusal(dir.path()), "config.json", key);
    }
    let dir = folder();
    std::fs::write(dir.path().join("config.json"), "{ not json").unwrap();
    assert!(refusal(dir.path()).contains("config.json"));
    let dir = folder();
    std::fs::write(
        dir.path().join("config.json"),
        CONFIG.replace("\"dim_model\": 16,", ""),
    )
    .unwrap();
    assert_names(&refusal(dir.path()), "config.json", "dim_model");
}
