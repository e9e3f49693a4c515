//! The model behind the service, as a small trait: the real service plugs the candle networks
//! (`candle_engine`), the IPC benchmark and the allocation test plug `NoopEngine`.

use samtm_sampler::SamplingConfig;
use samtm_shm_schemas::validate::StepRef;
use samtm_shm_schemas::ViewRole;

/// What the service needs to know about a model.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineSpec {
    /// Action dimension A.
    pub action_dim: usize,
    /// Chunk length k of the model's head.
    pub chunk: usize,
    /// Default query period s.
    pub period: usize,
    /// Default ensembling decay m.
    pub decay: f32,
    /// Roles of the views the model expects, in order.
    pub views: Vec<ViewRole>,
    /// Proprio values the model expects.
    pub proprio_dim: usize,
    /// Length of the task embedding the model takes.
    pub task_dim: usize,
    /// Query points per view (0 for BC: no planner).
    pub points_per_view: usize,
    /// Time steps per predicted track.
    pub track_len: usize,
    /// Frames before a query step that its answer depends on (the policy's window less one,
    /// at least one with the head's proprio change): the service runs
    /// [`Engine::observe`] on the steps between queries that are this close to the next one,
    /// so the policy sees consecutive frames as in training, whatever the query period.
    /// 0 for a model without history.
    pub lookback: usize,
    /// Query-point sampling (None when the model takes no points).
    pub sampling: Option<SamplingConfig>,
    /// Human-readable description (preset, variant).
    pub description: String,
}

/// One batch element: a validated step (borrowing shared memory) and its query points.
#[derive(Debug, Clone, Copy)]
pub struct EngineInput<'a> {
    /// The request.
    pub step: StepRef<'a>,
    /// views x points x 2 normalised query points.
    pub query_points: &'a [f32],
}

/// Outputs of a batch, in batch order; sized by the engine's spec.
#[derive(Debug, Clone)]
pub struct BatchOutput {
    /// B x k x A actions (denormalised).
    pub chunks: Vec<f32>,
    /// B x views x points x track_len x 2 tracks.
    pub tracks: Vec<f32>,
}

impl BatchOutput {
    /// No room (a placeholder while the buffers are out with the model thread).
    pub fn empty() -> Self {
        Self {
            chunks: Vec::new(),
            tracks: Vec::new(),
        }
    }

    /// Pre-allocates room for `max_batch` elements.
    pub fn with_capacity(spec: &EngineSpec, max_batch: usize) -> Self {
        let per_chunk = spec.chunk * spec.action_dim;
        let per_tracks = spec.views.len() * spec.points_per_view * spec.track_len * 2;
        Self {
            chunks: vec![0.0; per_chunk * max_batch],
            tracks: vec![0.0; per_tracks * max_batch],
        }
    }
}

/// Where a batch's time went (microseconds).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EngineTimings {
    /// Resizing views and building tensors.
    pub preprocess_us: u32,
    /// Track planner.
    pub planner_us: u32,
    /// Policy.
    pub policy_us: u32,
}

/// Why a forward pass failed.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The request does not fit the model (views, proprio).
    #[error("input does not fit the model: {0}")]
    Input(String),
    /// The networks failed.
    #[error("model failed: {0}")]
    Model(String),
}

/// A model that turns a batch of steps into chunks (and tracks). `Send`, because the service
/// runs it on a thread of its own (`ServiceConfig::model_thread`).
pub trait Engine: Send + 'static {
    /// Per-session model state (e.g. the policy's temporal history). Cloned before each
    /// batch so a step whose output is refused leaves the session as it was.
    type State: Default + Send + Clone;

    /// The model's shape.
    fn spec(&self) -> &EngineSpec;

    /// Runs one batch. `states[i]` belongs to `inputs[i]`'s session; `out` has room for the
    /// batch. Chunks go to `out.chunks[i * k * A ..]`, tracks to `out.tracks[i * V*P*T*2 ..]`.
    fn run(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [Self::State],
        out: &mut BatchOutput,
    ) -> Result<EngineTimings, EngineError>;

    /// The names of the models a client may pick at episode start, for a repository of
    /// models (`crate::repository`); None for a single model, which takes no name.
    fn models(&self) -> Option<std::sync::Arc<crate::repository::ModelNames>> {
        None
    }

    /// Adds a batch of steps between queries to their sessions' histories without producing
    /// chunks (called only when `spec().lookback > 0`). A model without history has nothing
    /// to do.
    fn observe(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [Self::State],
    ) -> Result<EngineTimings, EngineError> {
        let _ = (inputs, states);
        Ok(EngineTimings::default())
    }
}

/// A model that does nothing: chunk row j = proprio (first A values, zero-padded) + j.
/// Used by the IPC benchmark and the allocation test to measure the service path alone.
#[derive(Debug, Clone)]
pub struct NoopEngine {
    spec: EngineSpec,
}

impl NoopEngine {
    /// A no-op model with this shape.
    pub fn new(spec: EngineSpec) -> Self {
        Self { spec }
    }

    /// A small default shape: k=8, s=1, A=7, two views (external + wrist), no query points.
    pub fn default_spec() -> EngineSpec {
        EngineSpec {
            action_dim: 7,
            chunk: 8,
            period: 1,
            decay: 0.1,
            views: vec![ViewRole::External, ViewRole::Wrist],
            proprio_dim: 9,
            task_dim: 0,
            points_per_view: 0,
            track_len: 0,
            lookback: 0,
            sampling: None,
            description: "no-op engine".to_owned(),
        }
    }
}

/// The no-op engine keeps no state.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoState;

impl Engine for NoopEngine {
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
        let (k, a) = (self.spec.chunk, self.spec.action_dim);
        for (b, input) in inputs.iter().enumerate() {
            let chunk = out
                .chunks
                .get_mut(b * k * a..(b + 1) * k * a)
                .ok_or_else(|| EngineError::Input("batch larger than the output buffer".into()))?;
            for (j, row) in chunk.chunks_exact_mut(a).enumerate() {
                for (i, v) in row.iter_mut().enumerate() {
                    let p = if i < input.step.proprio_len() {
                        input.step.proprio_at(i)
                    } else {
                        0.0
                    };
                    *v = p + j as f32;
                }
            }
        }
        Ok(EngineTimings::default())
    }
}
