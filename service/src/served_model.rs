//! The engine `samtm-service serve` runs: a samtm checkpoint (`candle_engine`) or a LeRobot
//! ACT folder (`act_engine`), told apart by the folder's `config.json`, behind one type so a
//! model repository (`serve --models`) can hold either kind (each repository still serves one
//! interface: every model in it must take the same views, proprio and chunk).

use std::path::Path;

use candle_core::Device;
use samtm_models::act::ActConfig;
use samtm_models::PolicyHistory;

use crate::act_engine::ActEngine;
use crate::candle_engine::{CandleEngine, LoadError};
use crate::engine::{
    BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings, NoState,
};

/// A samtm checkpoint or a LeRobot ACT policy.
#[derive(Debug)]
pub enum ServedModel {
    /// A samtm checkpoint (planner + policy).
    Samtm(Box<CandleEngine>),
    /// A LeRobot ACT folder.
    LeRobotAct(Box<ActEngine>),
}

impl ServedModel {
    /// Loads `dir`: a LeRobot policy folder when its config.json has a `type`, else a samtm
    /// checkpoint.
    pub fn load(dir: &Path, device: Device) -> Result<Self, LoadError> {
        if ActConfig::is_lerobot_dir(dir) {
            Ok(Self::LeRobotAct(Box::new(ActEngine::load(dir, device)?)))
        } else {
            Ok(Self::Samtm(Box::new(CandleEngine::load(dir, device)?)))
        }
    }
}

impl Engine for ServedModel {
    /// A samtm policy's history; an ACT session keeps none (the value is left empty).
    type State = PolicyHistory;

    fn spec(&self) -> &EngineSpec {
        match self {
            Self::Samtm(e) => e.spec(),
            Self::LeRobotAct(e) => e.spec(),
        }
    }

    fn run(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [PolicyHistory],
        out: &mut BatchOutput,
    ) -> Result<EngineTimings, EngineError> {
        match self {
            Self::Samtm(e) => e.run(inputs, states, out),
            Self::LeRobotAct(e) => e.run(inputs, &mut vec![NoState; inputs.len()], out),
        }
    }

    fn observe(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [PolicyHistory],
    ) -> Result<EngineTimings, EngineError> {
        match self {
            Self::Samtm(e) => e.observe(inputs, states),
            Self::LeRobotAct(e) => e.observe(inputs, &mut vec![NoState; inputs.len()]),
        }
    }
}
