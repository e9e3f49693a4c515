//! `--resume`: the run's stored arguments win over the command line's, so a resumed run is the
//! same run (same data, sizes, schedule and seeds).

use std::path::Path;

use serde::de::DeserializeOwned;

use crate::error::TrainError;
use crate::run_dir::{RunDir, TrainState};

/// The arguments stored in `out`'s latest snapshot, if there is one. Also read by runs that
/// only score or reuse a finished run (a planner's score, an inverse model), so resuming is
/// logged by [`resumed_args`], not here.
pub fn stored_args<A: DeserializeOwned>(out: &Path, kind: &str) -> Result<Option<A>, TrainError> {
    if !out.join("training").is_dir() {
        return Ok(None);
    }
    let run_dir = RunDir::new(out)?;
    let Some(snapshot) = run_dir.latest()? else {
        return Ok(None);
    };
    // The kind first, so that another kind of run is named as such (its arguments would not
    // parse as this kind's).
    let state: TrainState<serde_json::Value> = RunDir::read_state(&snapshot)?;
    if state.kind != kind {
        return Err(TrainError::Config(format!(
            "{} holds a {} run, not a {kind} run",
            out.display(),
            state.kind
        )));
    }
    tracing::debug!(step = state.step, "read the stored arguments");
    let path = snapshot.join(crate::run_dir::STATE_FILE);
    serde_json::from_value(state.args)
        .map(Some)
        .map_err(|source| TrainError::Json { path, source })
}

/// The arguments a run goes on with: with `--resume` (`resume`) the stored arguments of `out`
/// when it holds a run, otherwise `args` (a fresh start).
pub fn resumed_args<A: DeserializeOwned>(
    out: &Path,
    kind: &str,
    args: A,
    resume: bool,
) -> Result<A, TrainError> {
    if !resume {
        return Ok(args);
    }
    match stored_args(out, kind)? {
        Some(stored) => {
            tracing::info!("resuming with the stored arguments");
            Ok(stored)
        }
        None => Ok(args),
    }
}
