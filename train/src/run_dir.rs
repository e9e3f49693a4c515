//! Training checkpoints inside the output folder, for `--resume`.
//!
//! `<out>/training/step-XXXXXXXX/` holds `model.safetensors` (every variable of the trained
//! network, BatchNorm running statistics included), `optimizer.safetensors` (AdamW moments) and
//! `state.json` (step, RNG state, loss history, the run's arguments). A snapshot is written to
//! a temporary folder and renamed; then `<out>/training/latest` (a one-line file, written
//! atomically) is switched to it and older snapshots are removed. A crash at any point leaves
//! `latest` naming a complete snapshot.

use std::path::{Path, PathBuf};

use candle_nn::VarMap;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;
use crate::history::History;
use crate::optim::AdamW;
use crate::rng::RngState;

const MODEL_FILE: &str = "model.safetensors";
const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub(crate) const STATE_FILE: &str = "state.json";
const LATEST_FILE: &str = "latest";

/// What `state.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState<A> {
    /// `planner` or `policy`.
    pub kind: String,
    pub args: A,
    /// Optimiser steps done.
    pub step: u64,
    pub rng: RngState,
    pub history: History,
    /// Training seconds so far (over all resumed runs).
    pub elapsed_s: f64,
}

/// The output folder of a run.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

/// A JSON file as `T`; errors name the file.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, TrainError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    serde_json::from_str(&text).map_err(|source| TrainError::Json {
        path: path.to_path_buf(),
        source,
    })
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl RunDir {
    pub fn new(root: &Path) -> Result<Self, TrainError> {
        std::fs::create_dir_all(root.join("training")).map_err(io(root))?;
        Ok(Self {
            root: root.to_path_buf(),
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn training(&self) -> PathBuf {
        self.root.join("training")
    }

    /// The newest complete snapshot, if any.
    pub fn latest(&self) -> Result<Option<PathBuf>, TrainError> {
        let pointer = self.training().join(LATEST_FILE);
        match std::fs::read_to_string(&pointer) {
            Ok(name) => {
                let dir = self.training().join(name.trim());
                if dir.join(STATE_FILE).is_file() {
                    Ok(Some(dir))
                } else {
                    Err(TrainError::Config(format!(
                        "{} names {}, which is not a complete snapshot",
                        pointer.display(),
                        dir.display()
                    )))
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io(&pointer)(e)),
        }
    }

    /// Writes a snapshot and makes it the latest.
    pub fn save<A: Serialize>(
        &self,
        varmap: &VarMap,
        optimizer: &AdamW,
        state: &TrainState<A>,
    ) -> Result<PathBuf, TrainError> {
        let _span = tracing::debug_span!("snapshot", step = state.step).entered();
        let name = format!("step-{:08}", state.step);
        let final_dir = self.training().join(&name);
        let tmp = self
            .training()
            .join(format!(".{name}.tmp-{}", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        varmap.save(tmp.join(MODEL_FILE))?;
        optimizer.save(&tmp.join(OPTIMIZER_FILE))?;
        let json = serde_json::to_vec_pretty(state).map_err(|source| TrainError::Json {
            path: tmp.join(STATE_FILE),
            source,
        })?;
        std::fs::write(tmp.join(STATE_FILE), json).map_err(io(&tmp))?;
        if final_dir.exists() {
            std::fs::remove_dir_all(&final_dir).map_err(io(&final_dir))?;
        }
        std::fs::rename(&tmp, &final_dir).map_err(io(&final_dir))?;
        crate::atomic::write_bytes(&self.training().join(LATEST_FILE), name.as_bytes())?;
        self.remove_old(&name)?;
        Ok(final_dir)
    }

    fn remove_old(&self, keep: &str) -> Result<(), TrainError> {
        let dir = self.training();
        for entry in std::fs::read_dir(&dir).map_err(io(&dir))? {
            let path = entry.map_err(io(&dir))?.path();
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if path.is_dir() && name.starts_with("step-") && name != keep {
                std::fs::remove_dir_all(&path).map_err(io(&path))?;
            }
        }
        Ok(())
    }

    /// Reads a snapshot's state.
    pub fn read_state<A: DeserializeOwned>(snapshot: &Path) -> Result<TrainState<A>, TrainError> {
        read_json(&snapshot.join(STATE_FILE))
    }

    /// Restores the network variables and the optimiser of a snapshot.
    pub fn restore(
        snapshot: &Path,
        varmap: &mut VarMap,
        optimizer: &mut AdamW,
        step: u64,
    ) -> Result<(), TrainError> {
        varmap.load(snapshot.join(MODEL_FILE))?;
        optimizer.load(&snapshot.join(OPTIMIZER_FILE), step)?;
        Ok(())
    }
}
