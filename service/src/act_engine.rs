//! A LeRobot ACT policy behind the service (`samtm_models::act`): the folder `lerobot-train`
//! or `save_pretrained` wrote, served unchanged with the same protocol as samtm's own
//! checkpoints.
//!
//! - Views: one per camera. A camera whose name says wrist, hand or gripper takes the `wrist`
//!   role, every other camera `external`; on the wire the views come ordered by role (external
//!   first), each role in the config's camera order, which is how the clients send them.
//!   Any image size is accepted (LeRobot's ACT preprocessing does not resize either).
//! - Proprio = `observation.state`; the actions leave de-normalised.
//! - Execution: with `temporal_ensemble_coeff` the model runs every step and the service
//!   ensembles with m = the coefficient (LeRobot's rule, oldest prediction i = 0); without it
//!   the model runs every `n_action_steps` steps and each step takes the newest chunk's row
//!   (m at the limit selects one chunk exactly), as LeRobot's action queue does.

use std::path::Path;
use std::time::Instant;

use candle_core::Device;
use samtm_models::act::{ActImage, ActObservation, ActPolicy};
use samtm_shm_schemas::ViewRole;

use crate::candle_engine::LoadError;
use crate::engine::{
    BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings, NoState,
};
use crate::ensembler::MAX_DECAY;

/// The ACT engine.
#[derive(Debug)]
pub struct ActEngine {
    policy: ActPolicy,
    spec: EngineSpec,
    /// Wire position -> camera index in the config.
    camera_of_view: Vec<usize>,
    chunks: Vec<f32>,
    state: Vec<f32>,
}

/// The role a LeRobot camera name implies.
pub fn role_of_camera(name: &str) -> ViewRole {
    let n = name.to_ascii_lowercase();
    if ["wrist", "hand", "gripper"].iter().any(|w| n.contains(w)) {
        ViewRole::Wrist
    } else {
        ViewRole::External
    }
}

impl ActEngine {
    /// Loads the LeRobot policy folder `dir`.
    pub fn load(dir: &Path, device: Device) -> Result<Self, LoadError> {
        let policy = ActPolicy::load(dir, &device)?;
        let c = policy.config();
        if c.env_state_dim.is_some() {
            return Err(LoadError::Unservable(
                "the policy takes observation.environment_state, which the protocol does not carry"
                    .into(),
            ));
        }
        use samtm_shm_schemas::{MAX_ACTION_DIM, MAX_CHUNK, MAX_PROPRIO, MAX_VIEWS};
        for (what, got, max) in [
            ("cameras", c.cameras.len(), MAX_VIEWS),
            ("chunk_size", c.chunk, MAX_CHUNK),
            ("action values", c.action_dim, MAX_ACTION_DIM),
            ("state values", c.state_dim.unwrap_or(0), MAX_PROPRIO),
        ] {
            if got > max {
                return Err(LoadError::Unservable(format!(
                    "{got} {what}: the protocol carries at most {max}"
                )));
            }
        }
        let mut camera_of_view: Vec<usize> = (0..c.cameras.len()).collect();
        camera_of_view.sort_by_key(|&i| role_of_camera(c.cameras[i].name()) as u32);
        let views = camera_of_view
            .iter()
            .map(|&i| role_of_camera(c.cameras[i].name()))
            .collect();
        let (period, decay) = match c.temporal_ensemble_coeff {
            Some(m) => (1, m as f32),
            None => (c.n_action_steps, -MAX_DECAY),
        };
        if decay.is_nan() || decay.abs() > MAX_DECAY {
            return Err(LoadError::Unservable(format!(
                "temporal_ensemble_coeff {decay} is outside the service's range |m| <= {MAX_DECAY}"
            )));
        }
        let names: Vec<String> = camera_of_view
            .iter()
            .map(|&i| {
                format!(
                    "{} {}x{}",
                    c.cameras[i].name(),
                    c.cameras[i].width,
                    c.cameras[i].height
                )
            })
            .collect();
        let spec = EngineSpec {
            action_dim: c.action_dim,
            chunk: c.chunk,
            period,
            decay,
            views,
            proprio_dim: c.state_dim.unwrap_or(0),
            task_dim: 0,
            points_per_view: 0,
            track_len: 0,
            lookback: 0,
            sampling: None,
            description: format!(
                "LeRobot ACT ({}, dim {}, {}+{} layers, chunk {}; views in order: {})",
                c.backbone,
                c.dim_model,
                c.n_encoder_layers,
                c.n_decoder_layers,
                c.chunk,
                names.join(", ")
            ),
        };
        Ok(Self {
            policy,
            spec,
            camera_of_view,
            chunks: Vec::new(),
            state: Vec::new(),
        })
    }

    /// The policy.
    pub fn policy(&self) -> &ActPolicy {
        &self.policy
    }

    fn run_group(
        &mut self,
        inputs: &[EngineInput<'_>],
        out: &mut [f32],
    ) -> Result<(), EngineError> {
        let cameras = self.camera_of_view.len();
        let d = self.spec.proprio_dim;
        self.state.clear();
        let mut images: Vec<ActImage<'_>> = Vec::with_capacity(inputs.len() * cameras);
        for input in inputs {
            let start = images.len();
            images.extend(std::iter::repeat_n(
                ActImage {
                    rgb: &[],
                    height: 0,
                    width: 0,
                },
                cameras,
            ));
            for (view, &cam) in input.step.views().zip(&self.camera_of_view) {
                images[start + cam] = ActImage {
                    rgb: view.rgb,
                    height: view.height as usize,
                    width: view.width as usize,
                };
            }
            self.state.extend((0..d).map(|i| input.step.proprio_at(i)));
        }
        let obs: Vec<ActObservation<'_>> = (0..inputs.len())
            .map(|b| ActObservation {
                images: &images[b * cameras..(b + 1) * cameras],
                state: &self.state[b * d..(b + 1) * d],
                env_state: &[],
            })
            .collect();
        self.policy
            .predict_chunks(&obs, &mut self.chunks)
            .map_err(|e| EngineError::Model(e.to_string()))?;
        out.copy_from_slice(&self.chunks);
        Ok(())
    }
}

impl Engine for ActEngine {
    type State = NoState;

    fn spec(&self) -> &EngineSpec {
        &self.spec
    }

    fn run(
        &mut self,
        inputs: &[EngineInput<'_>],
        _states: &mut [NoState],
        out: &mut BatchOutput,
    ) -> Result<EngineTimings, EngineError> {
        let t0 = Instant::now();
        let per = self.spec.chunk * self.spec.action_dim;
        if out.chunks.len() < inputs.len() * per {
            return Err(EngineError::Input(
                "batch larger than the output buffer".into(),
            ));
        }
        let sizes = |i: &EngineInput<'_>| -> Vec<(u32, u32)> {
            i.step.views().map(|v| (v.width, v.height)).collect()
        };
        // One forward pass over the batch when every session sends the same sizes (one
        // tensor per camera), else one per session.
        let same = inputs.windows(2).all(|w| sizes(&w[0]) == sizes(&w[1]));
        if same {
            self.run_group(inputs, &mut out.chunks[..inputs.len() * per])?;
        } else {
            for (b, input) in inputs.iter().enumerate() {
                let dst = &mut out.chunks[b * per..(b + 1) * per];
                self.run_group(std::slice::from_ref(input), dst)?;
            }
        }
        Ok(EngineTimings {
            preprocess_us: 0,
            planner_us: 0,
            policy_us: t0.elapsed().as_micros().min(u128::from(u32::MAX)) as u32,
        })
    }
}
