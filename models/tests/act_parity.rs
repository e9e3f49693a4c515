//! Parity with LeRobot: ACT policies written by LeRobot's own `save_pretrained`
//! (tools/lerobot/make_act_parity.py), loaded by samtm, must give LeRobot's de-normalised
//! chunks within 1e-4 on the same inputs. The checkpoints are made at test time by
//! scripts/test.d/70-lerobot-parity.sh, which sets `SAMTM_ACT_PARITY_DIR` (ResNet-18 alone
//! is 44 MB, too large to commit); the test is ignored elsewhere and fails without it.
//! The ensembled / queued `select_action` outputs are checked by the service's test.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use samtm_models::act::{ActImage, ActObservation, ActPolicy};

const TOLERANCE: f32 = 1e-4;

fn parity_dirs() -> Option<Vec<PathBuf>> {
    let root = PathBuf::from(std::env::var_os("SAMTM_ACT_PARITY_DIR")?);
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .expect("SAMTM_ACT_PARITY_DIR is readable")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("parity.safetensors").exists())
        .collect();
    dirs.sort();
    assert!(
        !dirs.is_empty(),
        "no parity fixtures under {}",
        root.display()
    );
    Some(dirs)
}

fn check_dir(dir: &Path) -> f32 {
    let dev = Device::Cpu;
    let policy = ActPolicy::load(dir, &dev).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let fixture =
        candle_core::safetensors::load(dir.join("parity.safetensors"), &dev).expect("fixture");
    let get = |k: &str| -> &Tensor { fixture.get(k).unwrap_or_else(|| panic!("fixture key {k}")) };
    let c = policy.config();
    let state = get("state").to_vec2::<f32>().expect("state");
    let chunks = get("chunks")
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("chunks");
    let images: Vec<Vec<u8>> = c
        .cameras
        .iter()
        .map(|cam| {
            get(&format!("images.{}", cam.name()))
                .flatten_all()
                .and_then(|t| t.to_vec1::<u8>())
                .expect("images")
        })
        .collect();
    let steps = state.len();
    let per_image: Vec<usize> = c
        .cameras
        .iter()
        .map(|cam| cam.height * cam.width * 3)
        .collect();
    let per_chunk = c.chunk * c.action_dim;
    let mut worst = 0f32;
    let mut out = Vec::new();
    // All steps as one batch and step by step: both must match.
    for batch in [steps, 1] {
        for start in (0..steps).step_by(batch) {
            let views: Vec<Vec<ActImage>> = (start..start + batch)
                .map(|t| {
                    images
                        .iter()
                        .zip(&per_image)
                        .zip(&c.cameras)
                        .map(|((img, &n), cam)| ActImage {
                            rgb: &img[t * n..(t + 1) * n],
                            height: cam.height,
                            width: cam.width,
                        })
                        .collect()
                })
                .collect();
            let obs: Vec<ActObservation> = (start..start + batch)
                .zip(&views)
                .map(|(t, v)| ActObservation {
                    images: v,
                    state: &state[t],
                    env_state: &[],
                })
                .collect();
            policy.predict_chunks(&obs, &mut out).expect("predict");
            let want = &chunks[start * per_chunk..(start + batch) * per_chunk];
            for (a, b) in out.iter().zip(want) {
                worst = worst.max((a - b).abs());
            }
        }
    }
    println!(
        "{}: {steps} steps, chunk {}x{}, max |samtm - LeRobot| = {worst:.2e}",
        dir.display(),
        c.chunk,
        c.action_dim
    );
    worst
}

#[test]
#[ignore = "needs LeRobot's fixtures: scripts/test.d/70-lerobot-parity.sh runs it with SAMTM_ACT_PARITY_DIR"]
fn act_chunks_match_lerobot() {
    let dirs = parity_dirs()
        .expect("SAMTM_ACT_PARITY_DIR is not set (scripts/test.d/70-lerobot-parity.sh sets it)");
    for dir in dirs {
        let worst = check_dir(&dir);
        assert!(
            worst < TOLERANCE,
            "{}: max error {worst} >= {TOLERANCE}",
            dir.display()
        );
    }
}
