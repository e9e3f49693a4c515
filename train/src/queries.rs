//! Query points for one (episode, step, view) and their ground-truth tracks.
//!
//! Points come from samtm-sampler (mask quotas for external views in SAMTM, the double grid for
//! wrist views and for ATM), seeded by `derive_seed(base, [episode, step, view, repetition])`.
//! Ground truth follows samtm-dataset's nearest-labelled-point rule; steps past the episode end
//! repeat the last position. A point gets weight 0 when the rule finds no visible point of its
//! class, or when the nearest one is farther than `max_match_px`.

use samtm_dataset::{ground_truth_track, GtSource, ViewData};
use samtm_sampler::{derive_seed, Sampler, SamplingConfig, Scratch};

use crate::error::TrainError;

/// Samples query points and builds ground-truth tracks; owns its scratch buffers.
#[derive(Debug)]
pub struct QueryBuilder {
    sampler: Sampler,
    scratch: Scratch,
    labels: Vec<u8>,
    track_xy: Vec<f32>,
    track_vis: Vec<u8>,
    /// Largest accepted distance between a query and its matched tracked point, in pixels.
    pub max_match_px: f32,
}

/// Query points of one view: `xy` interleaved (N * 2), `labels` per point (0 = grid).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Queries {
    pub xy: Vec<f32>,
    pub labels: Vec<u8>,
}

impl QueryBuilder {
    pub fn new(config: SamplingConfig) -> Result<Self, TrainError> {
        Ok(Self {
            sampler: Sampler::new(config)?,
            scratch: Scratch::new(),
            labels: Vec::new(),
            track_xy: Vec::new(),
            track_vis: Vec::new(),
            max_match_px: 3.0,
        })
    }

    pub fn points_per_view(&self) -> usize {
        self.sampler.points_per_view()
    }

    /// Samples the query points of `view` at step `t`.
    pub fn sample(
        &mut self,
        view: &ViewData<'_>,
        t: usize,
        seed: u64,
        out: &mut Queries,
    ) -> Result<(), TrainError> {
        let n = self.sampler.points_per_view();
        out.xy.resize(2 * n, 0.0);
        out.labels.resize(n, 0);
        let map = view.label_map(t).ok_or_else(|| {
            TrainError::Config(format!(
                "view {} has no step {t} (of {})",
                view.meta().name,
                view.num_steps()
            ))
        })?;
        self.sampler.sample_view(
            view.meta().role,
            &map,
            seed,
            &mut self.scratch,
            &mut out.xy,
            &mut out.labels,
        )?;
        Ok(())
    }

    /// Writes the ground-truth tracks of `queries` from step `t` in (T, N, 2) order into
    /// `tracks` (appended) and one weight per point into `weights` (appended).
    pub fn ground_truth(
        &mut self,
        view: &ViewData<'_>,
        t: usize,
        queries: &Queries,
        horizon: usize,
        tracks: &mut Vec<f32>,
        weights: &mut Vec<f32>,
    ) -> Result<(), TrainError> {
        let n = queries.labels.len();
        let base = tracks.len();
        tracks.resize(base + horizon * n * 2, 0.0);
        self.track_xy.resize(2 * horizon, 0.0);
        self.track_vis.resize(horizon, 0);
        self.labels.clear();
        for i in 0..n {
            let q = [queries.xy[2 * i], queries.xy[2 * i + 1]];
            let source = ground_truth_track(
                view,
                t,
                q,
                queries.labels[i],
                horizon,
                &mut self.track_xy,
                &mut self.track_vis,
            )?;
            let w = match source {
                GtSource::Nearest { distance_px, .. } if distance_px <= self.max_match_px => 1.0,
                GtSource::Nearest { .. } | GtSource::Unmatched => 0.0,
                GtSource::Background => 1.0,
            };
            weights.push(w);
            for k in 0..horizon {
                let o = base + (k * n + i) * 2;
                tracks[o] = self.track_xy[2 * k];
                tracks[o + 1] = self.track_xy[2 * k + 1];
            }
        }
        Ok(())
    }
}

/// The seed of one sampling of (episode, step, view) number `repetition`.
pub fn query_seed(base: u64, episode: usize, t: usize, view: usize, repetition: u32) -> u64 {
    derive_seed(
        base,
        &[episode as u64, t as u64, view as u64, u64::from(repetition)],
    )
}
