//! Ground truth for a sampled query point (see `docs/dataset.md`).

use crate::error::GtError;
use crate::reader::ViewData;

/// Where a query point's ground-truth track came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GtSource {
    /// The track of tracked point `index`, the nearest visible point of the query's class at
    /// step t, `distance_px` pixels away, shifted to start at the query.
    Nearest { index: usize, distance_px: f32 },
    /// Background query in a view without tracked background points: it stands still
    /// (visible).
    Background,
    /// The class has no visible tracked point at step t: a still track marked invisible
    /// (training should not supervise it).
    Unmatched,
}

/// Writes the ground-truth track of query `(x, y)` (normalised) of class `class` sampled at
/// step `t`, for steps `t .. t + horizon` (clamped to the last step), into `out_xy`
/// (2 * horizon, interleaved) and `out_visible` (horizon).
///
/// The class decides the candidates: a mask point has its class; a grid point (class 0)
/// takes the class of the pixel it falls on at step t. On background it follows the nearest
/// tracked background point (class 0) where the view has them (a moving camera: the wrist
/// view's table moves in its image), and stands still where it has none (a fixed camera).
/// The track is the nearest visible same-class tracked point's track (pixel distance),
/// translated so it starts exactly at the query: `q + p_i(t + k) - p_i(t)`; visibility is that
/// point's.
pub fn ground_truth_track(
    view: &ViewData<'_>,
    t: usize,
    query: [f32; 2],
    class: u8,
    horizon: usize,
    out_xy: &mut [f32],
    out_visible: &mut [u8],
) -> Result<GtSource, GtError> {
    let steps = view.num_steps();
    if out_xy.len() != 2 * horizon || out_visible.len() != horizon {
        return Err(GtError::Output {
            got: out_xy.len(),
            got_vis: out_visible.len(),
            horizon,
        });
    }
    let [qx, qy] = query;
    if !(qx.is_finite() && qy.is_finite()) {
        return Err(GtError::Query { x: qx, y: qy });
    }
    let step_err = GtError::Step { t, steps };
    let (points_t, visible_t) = match (view.points(t), view.visible(t)) {
        (Some(p), Some(v)) => (p, v),
        _ => return Err(step_err),
    };
    let class = if class != 0 {
        class
    } else {
        label_under(view, t, qx, qy).unwrap_or(0)
    };
    let still = |out_xy: &mut [f32], out_visible: &mut [u8], vis: u8| {
        for pair in out_xy.chunks_exact_mut(2) {
            pair[0] = qx;
            pair[1] = qy;
        }
        out_visible.fill(vis);
    };
    // Background stands still in a view without tracked background points (a fixed camera);
    // a moving camera's view tracks some (class 0), and the background follows them.
    if class == 0 && !view.classes().contains(&0) {
        still(out_xy, out_visible, 1);
        return Ok(GtSource::Background);
    }

    let (w, h) = (view.width() as f32, view.height() as f32);
    let mut best: Option<(usize, f32)> = None;
    for (i, (&c, &vis)) in view.classes().iter().zip(visible_t).enumerate() {
        if c != class || vis == 0 {
            continue;
        }
        let dx = (points_t[2 * i] - qx) * w;
        let dy = (points_t[2 * i + 1] - qy) * h;
        let d2 = dx * dx + dy * dy;
        if best.is_none_or(|(_, b)| d2 < b) {
            best = Some((i, d2));
        }
    }
    let Some((index, d2)) = best else {
        still(out_xy, out_visible, 0);
        return Ok(GtSource::Unmatched);
    };
    let (x0, y0) = (points_t[2 * index], points_t[2 * index + 1]);
    for k in 0..horizon {
        let s = (t + k).min(steps - 1);
        let (p, v) = match (view.points(s), view.visible(s)) {
            (Some(p), Some(v)) => (p, v),
            _ => return Err(step_err),
        };
        out_xy[2 * k] = qx + p[2 * index] - x0;
        out_xy[2 * k + 1] = qy + p[2 * index + 1] - y0;
        out_visible[k] = v[index];
    }
    Ok(GtSource::Nearest {
        index,
        distance_px: d2.sqrt(),
    })
}

/// The seg label of the pixel containing normalised `(x, y)` at step t.
fn label_under(view: &ViewData<'_>, t: usize, x: f32, y: f32) -> Option<u8> {
    if !(0.0..1.0).contains(&x) || !(0.0..1.0).contains(&y) {
        return None;
    }
    let col = (x * view.width() as f32) as usize;
    let row = (y * view.height() as f32) as usize;
    view.label_map(t)?.get(col, row)
}
