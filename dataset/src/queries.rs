//! Query points with their ground-truth tracks: the sampler plus the ground-truth lookup, in
//! the layout training uses.

use samtm_sampler::{Sampler, Scratch};

use crate::error::QueryError;
use crate::gt::{ground_truth_track, GtSource};
use crate::reader::ViewData;

/// Sampled query points of one view at one step and their ground-truth tracks.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QueryTargets {
    /// P query points, interleaved normalised (x, y).
    pub query_xy: Vec<f32>,
    /// Class label of each query point (0 for grid points).
    pub labels: Vec<u8>,
    /// Ground-truth tracks, (horizon, P, 2) time-major like `tracks/<view>/points`;
    /// step 0 is the query itself.
    pub track_xy: Vec<f32>,
    /// Ground-truth visibility, (horizon, P).
    pub track_visible: Vec<u8>,
    /// Per query point: 1 if it has ground truth (nearest tracked point or background), 0 if
    /// its class had no visible tracked point at t (`GtSource::Unmatched`).
    pub supervised: Vec<u8>,
}

/// Samples `sampler.points_per_view()` query points on view `view` at step `t` (the view's
/// role picks masks or grid) and fills their ground-truth tracks for `t .. t + horizon`.
/// `out` is overwritten (its buffers are reused).
pub fn sample_query_targets(
    view: &ViewData<'_>,
    t: usize,
    sampler: &Sampler,
    seed: u64,
    horizon: usize,
    scratch: &mut Scratch,
    out: &mut QueryTargets,
) -> Result<(), QueryError> {
    let p = sampler.points_per_view();
    let labels_map = view.label_map(t).ok_or(QueryError::Step {
        t,
        steps: view.num_steps(),
    })?;
    out.query_xy.resize(2 * p, 0.0);
    out.labels.resize(p, 0);
    sampler.sample_view(
        view.meta().role,
        &labels_map,
        seed,
        scratch,
        &mut out.query_xy,
        &mut out.labels,
    )?;
    out.track_xy.resize(horizon * p * 2, 0.0);
    out.track_visible.resize(horizon * p, 0);
    out.supervised.resize(p, 0);
    let mut xy = vec![0.0f32; 2 * horizon];
    let mut vis = vec![0u8; horizon];
    for i in 0..p {
        let q = [out.query_xy[2 * i], out.query_xy[2 * i + 1]];
        let source = ground_truth_track(view, t, q, out.labels[i], horizon, &mut xy, &mut vis)?;
        out.supervised[i] = u8::from(!matches!(source, GtSource::Unmatched));
        for k in 0..horizon {
            out.track_xy[(k * p + i) * 2] = xy[2 * k];
            out.track_xy[(k * p + i) * 2 + 1] = xy[2 * k + 1];
            out.track_visible[k * p + i] = vis[k];
        }
    }
    Ok(())
}
