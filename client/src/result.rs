//! What a step returns (copied out of the response, which is released at once).

use std::time::Duration;

use samtm_shm_schemas::NUM_STAGES;

/// Predicted tracks of a model step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tracks {
    /// Views.
    pub views: usize,
    /// Points per view.
    pub points: usize,
    /// Steps per track.
    pub len: usize,
    /// views x points x len x 2 (x/W, y/H).
    pub tracks: Vec<f32>,
    /// views x points x 2 query points.
    pub query_points: Vec<f32>,
}

/// A served step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepResult {
    /// Step index served.
    pub step_index: u64,
    /// The ensembled action to execute now (A values).
    pub action: Vec<f32>,
    /// The latest chunk, k x A row-major.
    pub chunk: Vec<f32>,
    /// Rows of the chunk (k).
    pub chunk_len: usize,
    /// Row of `chunk` for this step.
    pub chunk_row: usize,
    /// The session's query period s.
    pub period: usize,
    /// The model ran for this step.
    pub model_ran: bool,
    /// A resend of a step the service had answered already (after a `Timeout`): this is a
    /// copy of that answer; nothing ran again.
    pub replayed: bool,
    /// Tracks, when asked for and the model ran.
    pub tracks: Option<Tracks>,
    /// Service-side microseconds per `samtm_shm_schemas::Stage`.
    pub timings_us: [u32; NUM_STAGES],
    /// Client-side round trip.
    pub round_trip: Duration,
}

/// The service's health and metrics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Health {
    /// Values in `samtm_shm_schemas::Metric` order.
    pub metrics: [u64; samtm_shm_schemas::NUM_METRICS],
}

impl Health {
    /// One metric.
    pub fn get(&self, metric: samtm_shm_schemas::Metric) -> u64 {
        self.metrics[metric as usize]
    }
}
