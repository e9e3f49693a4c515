//! The real engine: a samtm-models checkpoint (planner + policy) on candle. Per batch: resize
//! the views, straight from the request's shared memory, into the network's input tensor (one
//! per batch size, kept from step to step and written in place: the payload is read once and
//! written once, as f32 in 0..255, and the networks' first layers read it there), run the
//! planner once over all views of all sessions (views share the point count), then the policy
//! once for the batch, then denormalise.

use std::path::Path;
use std::time::Instant;

use candle_core::{CpuStorage, Device, InplaceOp1, Layout, Tensor};
use samtm_models::{Checkpoint, CheckpointConfig, PolicyHistory};
use samtm_shm_schemas::validate::TaskRef;

use crate::engine::{BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings};
use crate::tensor_io::resize_rgb_chw;

/// Why a checkpoint cannot be served.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// samtm-models failed to load it.
    #[error(transparent)]
    Model(#[from] samtm_models::ModelError),
    /// Its shape is outside the protocol's limits or inconsistent.
    #[error("checkpoint cannot be served: {0}")]
    Unservable(String),
}

/// The candle engine.
#[derive(Debug)]
pub struct CandleEngine {
    checkpoint: Checkpoint,
    spec: EngineSpec,
    device: Device,
    /// The input tensors (V * B, 3, S, S), index B - 1: allocated once per batch size.
    images: Vec<Option<Tensor>>,
    /// (address, length) of every view the last batch's preprocessing read.
    input_sources: Vec<(usize, usize)>,
    points: Vec<f32>,
    proprio: Vec<f32>,
    task: Vec<f32>,
}

fn model_err(e: impl std::fmt::Display) -> EngineError {
    EngineError::Model(e.to_string())
}

fn spec_of(config: &CheckpointConfig) -> Result<EngineSpec, LoadError> {
    let policy = &config.policy;
    let zero_tracks = policy.zero_tracks;
    let points = if zero_tracks {
        0
    } else {
        config.sampling.points_per_view as usize
    };
    if !zero_tracks && policy.points_per_view().iter().any(|&p| p != points) {
        return Err(LoadError::Unservable(format!(
            "policy view points {:?} differ from the sampler's {points} per view",
            policy.points_per_view()
        )));
    }
    let spec = EngineSpec {
        action_dim: policy.action_dim,
        chunk: config.chunk,
        period: config.ensembling.period.clamp(1, config.chunk.max(1)),
        decay: config.ensembling.decay as f32,
        views: config.views.iter().map(|v| v.role).collect(),
        proprio_dim: policy.proprio_dims.iter().sum(),
        task_dim: policy.task_dim,
        points_per_view: points,
        track_len: if zero_tracks {
            0
        } else {
            config.planner.horizon
        },
        lookback: policy.history_lookback(),
        sampling: if zero_tracks {
            None
        } else {
            Some(config.sampling.clone())
        },
        description: format!("{} {:?}", config.preset_name(), config.variant),
    };
    use samtm_shm_schemas::*;
    if spec.action_dim > MAX_ACTION_DIM
        || spec.chunk > MAX_CHUNK
        || spec.views.len() > MAX_VIEWS
        || spec.proprio_dim > MAX_PROPRIO
        || spec.points_per_view > MAX_TRACK_POINTS
        || spec.track_len > MAX_TRACK_LEN
    {
        return Err(LoadError::Unservable(format!(
            "shape {spec:?} exceeds the protocol limits"
        )));
    }
    Ok(spec)
}

impl CandleEngine {
    /// Loads a checkpoint directory onto `device` (the service uses `Device::Cpu`).
    pub fn load(dir: &Path, device: Device) -> Result<Self, LoadError> {
        let checkpoint = Checkpoint::load(dir, &device)?;
        Self::from_checkpoint(checkpoint, device)
    }

    /// Wraps a loaded checkpoint.
    pub fn from_checkpoint(checkpoint: Checkpoint, device: Device) -> Result<Self, LoadError> {
        let spec = spec_of(&checkpoint.config)?;
        Ok(Self {
            checkpoint,
            spec,
            device,
            images: Vec::new(),
            input_sources: Vec::new(),
            points: Vec::new(),
            proprio: Vec::new(),
            task: Vec::new(),
        })
    }

    /// The checkpoint's config.
    pub fn config(&self) -> &CheckpointConfig {
        &self.checkpoint.config
    }

    /// The address ranges (start, length) of the view bytes the last batch's preprocessing
    /// read, in batch order: where the zero-copy test checks that they lie in the request's
    /// shared memory.
    pub fn input_sources(&self) -> &[(usize, usize)] {
        &self.input_sources
    }

    /// The batch's input tensor, its views resized into it in place.
    fn write_images(&mut self, inputs: &[EngineInput<'_>]) -> Result<Tensor, EngineError> {
        let side = self.checkpoint.config.image_size;
        let (b, v) = (inputs.len(), self.spec.views.len());
        if b == 0 {
            return Err(EngineError::Input("empty batch".into()));
        }
        if let Some(i) = inputs.iter().find(|i| i.step.views().count() != v) {
            return Err(EngineError::Input(format!(
                "{} views sent, the checkpoint takes {v}",
                i.step.views().count()
            )));
        }
        self.input_sources.clear();
        for (vi, view) in inputs.iter().flat_map(|i| i.step.views().enumerate()) {
            let (w, h) = (view.width as usize, view.height as usize);
            if w == 0 || h == 0 || view.rgb.len() != w * h * 3 {
                return Err(EngineError::Input(format!(
                    "view {vi} has inconsistent sizes"
                )));
            }
            self.input_sources
                .push((view.rgb.as_ptr() as usize, view.rgb.len()));
        }
        if self.images.len() < b {
            self.images.resize(b, None);
        }
        let slot = &mut self.images[b - 1];
        let images = match slot {
            Some(t) => t.clone(),
            None => {
                let t = Tensor::zeros(
                    (v * b, 3, side, side),
                    candle_core::DType::F32,
                    &self.device,
                )
                .map_err(model_err)?;
                slot.insert(t).clone()
            }
        };
        images
            .inplace_op1(&ResizeViews { inputs, side })
            .map_err(model_err)?;
        Ok(images)
    }

    fn fill_inputs(&mut self, inputs: &[EngineInput<'_>]) -> Result<(), EngineError> {
        let cfg = &self.checkpoint.config;
        let (b, v) = (inputs.len(), self.spec.views.len());
        let pd = self.spec.proprio_dim;
        self.proprio.resize(b * pd, 0.0);
        for (bi, input) in inputs.iter().enumerate() {
            let row = &mut self.proprio[bi * pd..(bi + 1) * pd];
            for (i, x) in row.iter_mut().enumerate() {
                *x = input.step.proprio_at(i);
            }
            cfg.prepare_proprio(row);
        }
        let e = cfg.policy.task_dim;
        self.task.resize(b * e, 0.0);
        for (bi, input) in inputs.iter().enumerate() {
            let row = &mut self.task[bi * e..(bi + 1) * e];
            match input.step.task {
                TaskRef::None => row.fill(0.0),
                TaskRef::Embedding(bytes) if bytes.len() == e * 4 => {
                    for (x, c) in row.iter_mut().zip(bytes.chunks_exact(4)) {
                        *x = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    }
                }
                TaskRef::Embedding(bytes) => {
                    return Err(EngineError::Input(format!(
                        "task embedding has {} values, the checkpoint takes {e}",
                        bytes.len() / 4
                    )))
                }
                TaskRef::Text(_) => {
                    return Err(EngineError::Input(
                        "this checkpoint has no text encoder; send a task embedding".into(),
                    ))
                }
            }
        }
        let p = self.spec.points_per_view;
        self.points.resize(v * b * p * 2, 0.0);
        for (bi, input) in inputs.iter().enumerate() {
            for vi in 0..v {
                let src = input
                    .query_points
                    .get(vi * p * 2..(vi + 1) * p * 2)
                    .ok_or_else(|| EngineError::Input("query points missing".into()))?;
                let at = (vi * b + bi) * p * 2;
                self.points[at..at + p * 2].copy_from_slice(src);
            }
        }
        Ok(())
    }
}

/// Resizes every view of a batch into the input tensor's storage, view-major (all sessions of
/// view 0, then view 1: one slice per view for the policy), straight from the request.
struct ResizeViews<'a, 'b> {
    inputs: &'a [EngineInput<'b>],
    side: usize,
}

impl InplaceOp1 for ResizeViews<'_, '_> {
    fn name(&self) -> &'static str {
        "samtm-resize-views"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!("resize views: the input tensor is not f32");
        };
        let plane = 3 * self.side * self.side;
        let b = self.inputs.len();
        let start = layout.start_offset();
        for (bi, input) in self.inputs.iter().enumerate() {
            for (vi, view) in input.step.views().enumerate() {
                let at = start + (vi * b + bi) * plane;
                let out = data.get_mut(at..at + plane).ok_or_else(|| {
                    candle_core::Error::Msg("resize views: batch too large".into())
                })?;
                let ok = resize_rgb_chw(
                    view.rgb,
                    view.width as usize,
                    view.height as usize,
                    self.side,
                    out,
                );
                if !ok {
                    candle_core::bail!("view {vi} has inconsistent sizes");
                }
            }
        }
        Ok(())
    }
}

/// A batch's network inputs: every view of every session, the planner's tracks, proprio
/// groups and task embeddings.
struct Prepared {
    images: Vec<Tensor>,
    tracks: Vec<Tensor>,
    proprio: Vec<Tensor>,
    task: Tensor,
}

impl CandleEngine {
    /// Fills the input buffers, builds the tensors and runs the planner (all views of all
    /// sessions in one pass). Returns the inputs of the policy and the time spent before the
    /// planner.
    fn prepare_and_plan(
        &mut self,
        inputs: &[EngineInput<'_>],
    ) -> Result<(Prepared, Instant), EngineError> {
        let _pre = tracing::trace_span!("preprocess").entered();
        let images_all = self.write_images(inputs)?;
        self.fill_inputs(inputs)?;
        let cfg = &self.checkpoint.config;
        let (b, v) = (inputs.len(), self.spec.views.len());
        let p = self.spec.points_per_view;
        let task = Tensor::from_slice(&self.task, (b, cfg.policy.task_dim), &self.device)
            .map_err(model_err)?;
        let mut proprio = Vec::with_capacity(cfg.policy.proprio_dims.len());
        let proprio_all =
            Tensor::from_slice(&self.proprio, (b, self.spec.proprio_dim), &self.device)
                .map_err(model_err)?;
        let mut start = 0;
        for &g in &cfg.policy.proprio_dims {
            proprio.push(proprio_all.narrow(1, start, g).map_err(model_err)?);
            start += g;
        }
        drop(_pre);
        let planned_at = Instant::now();

        let mut tracks = Vec::new();
        if !cfg.policy.zero_tracks {
            let _span = tracing::trace_span!("planner", batch = b * v).entered();
            let points =
                Tensor::from_slice(&self.points, (v * b, p, 2), &self.device).map_err(model_err)?;
            let task_rep = Tensor::cat(&vec![&task; v], 0).map_err(model_err)?;
            let planned = self
                .checkpoint
                .planner
                .forward(&images_all, &points, &task_rep, false, false)
                .map_err(model_err)?;
            for vi in 0..v {
                tracks.push(planned.tracks.narrow(0, vi * b, b).map_err(model_err)?);
            }
        }
        let mut images = Vec::with_capacity(v);
        for vi in 0..v {
            images.push(images_all.narrow(0, vi * b, b).map_err(model_err)?);
        }
        let prepared = Prepared {
            images,
            tracks,
            proprio,
            task,
        };
        Ok((prepared, planned_at))
    }
}

impl Engine for CandleEngine {
    type State = PolicyHistory;

    fn spec(&self) -> &EngineSpec {
        &self.spec
    }

    fn run(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [PolicyHistory],
        out: &mut BatchOutput,
    ) -> Result<EngineTimings, EngineError> {
        let t0 = Instant::now();
        let (x, t1) = self.prepare_and_plan(inputs)?;
        let t2 = Instant::now();
        let cfg = &self.checkpoint.config;
        let (b, v) = (inputs.len(), self.spec.views.len());
        let (p, t_len) = (self.spec.points_per_view, self.spec.track_len);

        let _span = tracing::trace_span!("policy", batch = b).entered();
        let step = samtm_models::PolicyStepInput {
            images: &x.images,
            tracks: &x.tracks,
            proprio: &x.proprio,
            task: &x.task,
        };
        let chunks = self
            .checkpoint
            .policy
            .step(&step, states)
            .map_err(model_err)?;
        let chunks: Vec<f32> = chunks
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .map_err(model_err)?;
        let (k, a) = (self.spec.chunk, self.spec.action_dim);
        let dst = out
            .chunks
            .get_mut(..b * k * a)
            .ok_or_else(|| EngineError::Input("batch too large".into()))?;
        if chunks.len() != dst.len() {
            return Err(EngineError::Model(format!(
                "policy returned {} values, expected {}",
                chunks.len(),
                dst.len()
            )));
        }
        dst.copy_from_slice(&chunks);
        for row in dst.chunks_exact_mut(a) {
            cfg.finish_action(row);
        }
        if !x.tracks.is_empty() {
            let per = v * p * t_len * 2;
            for (vi, tracks) in x.tracks.iter().enumerate() {
                // (B, T, N, 2) -> per session, view vi: points x T x 2
                let t = tracks
                    .permute((0, 2, 1, 3))
                    .and_then(|t| t.contiguous())
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(model_err)?;
                for bi in 0..b {
                    let src = &t[bi * p * t_len * 2..(bi + 1) * p * t_len * 2];
                    let at = bi * per + vi * p * t_len * 2;
                    if let Some(d) = out.tracks.get_mut(at..at + src.len()) {
                        d.copy_from_slice(src);
                    }
                }
            }
        }
        Ok(timings(t0, t1, t2, Instant::now()))
    }

    fn observe(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [PolicyHistory],
    ) -> Result<EngineTimings, EngineError> {
        let t0 = Instant::now();
        let (x, t1) = self.prepare_and_plan(inputs)?;
        let t2 = Instant::now();
        let _span = tracing::trace_span!("policy_observe", batch = inputs.len()).entered();
        let step = samtm_models::PolicyStepInput {
            images: &x.images,
            tracks: &x.tracks,
            proprio: &x.proprio,
            task: &x.task,
        };
        self.checkpoint
            .policy
            .observe(&step, states)
            .map_err(model_err)?;
        Ok(timings(t0, t1, t2, Instant::now()))
    }
}

/// Per-stage microseconds from the instants a batch started, finished preprocessing, finished
/// the planner and finished the policy.
fn timings(t0: Instant, t1: Instant, t2: Instant, t3: Instant) -> EngineTimings {
    let us = |d: std::time::Duration| d.as_micros().min(u32::MAX as u128) as u32;
    EngineTimings {
        preprocess_us: us(t1 - t0),
        planner_us: us(t2 - t1),
        policy_us: us(t3 - t2),
    }
}
