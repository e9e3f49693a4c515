//! Whether the plan's error is the image's alignment with the planner's 16 px patches: per
//! group of query points (gripper, tool, cube on the external view), the RMS pixel error of the
//! group's predicted centroid displacement at horizon steps 4, 8 and 15, for the frame as it is
//! and for the mean over the frame translated by each (dx, dy) of SHIFTS x SHIFTS (the query
//! points translated with it; a displacement does not change under a translation), against
//! the ground truth; and per image axis the gain of the predicted displacement at step 15 on
//! the true one (cov / var: under 1, the planner moves a group less far than it went).
//!
//! `cargo run --release -p samtm-train --example plan_shift_ensemble -- CHECKPOINT_DIR EPISODE_DIR FIRST COUNT SHIFTS`
//!
//! SHIFTS: comma-separated pixel offsets at the network's size, e.g. `-6,-2,2,6`. Only the
//! episodes of FIRST..FIRST+COUNT in the planner's validation split (`samtm-train planner`'s
//! default: 10 %, seed 0), every 4th step of view 0.

use std::collections::BTreeMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use samtm_models::Checkpoint;
use samtm_train::episodes::EpisodeSet;
use samtm_train::image_ops::{push_chw, rgb_to_f32};
use samtm_train::queries::{query_seed, Queries, QueryBuilder};
use samtm_train::split::split_episodes;

const STEPS: [usize; 3] = [4, 8, 15];

/// Per group: squared px errors per step of `STEPS` (as is, mean over shifts) and, at step 15,
/// the sums for the per-axis gain (true, true^2, pred * true, pred) for both.
#[derive(Default)]
struct Acc {
    plain: [f64; 3],
    mean: [f64; 3],
    n: f64,
    gain_plain: [[f64; 4]; 2],
    gain_mean: [[f64; 4]; 2],
}

/// `hwc` (size x size x 3) translated by (dx, dy): the content moves right and down, the edges
/// repeat the border.
fn translate(hwc: &[f32], size: usize, dx: i32, dy: i32, out: &mut Vec<f32>) {
    out.clear();
    let last = size as i32 - 1;
    for y in 0..size as i32 {
        let sy = (y - dy).clamp(0, last) as usize;
        for x in 0..size as i32 {
            let sx = (x - dx).clamp(0, last) as usize;
            let o = (sy * size + sx) * 3;
            out.extend_from_slice(&hwc[o..o + 3]);
        }
    }
}

/// cov(pred, true) / var(true) from the sums (true, true^2, pred * true, pred).
fn gain(s: &[f64; 4], n: f64) -> f64 {
    let (t, p) = (s[0] / n, s[3] / n);
    (s[2] / n - p * t) / (s[1] / n - t * t)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: plan_shift_ensemble CHECKPOINT_DIR EPISODE_DIR FIRST COUNT SHIFTS";
    let ckpt = PathBuf::from(args.next().ok_or(usage)?);
    let dir = PathBuf::from(args.next().ok_or(usage)?);
    let first: usize = args.next().ok_or(usage)?.parse()?;
    let count: usize = args.next().ok_or(usage)?.parse()?;
    let offsets: Vec<i32> = args
        .next()
        .ok_or(usage)?
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let shifts: Vec<(i32, i32)> = offsets
        .iter()
        .flat_map(|&dy| offsets.iter().map(move |&dx| (dx, dy)))
        .collect();
    let dev = Device::Cpu;
    let ck = Checkpoint::load(&ckpt, &dev)?;
    let pc = &ck.config.planner;
    let (size, horizon) = (pc.image_size, pc.horizon);
    let set = EpisodeSet::open_dir(&dir, None)?;
    let split = split_episodes(set.len(), 0.1, 0);
    let mut queries = QueryBuilder::new(ck.config.sampling.clone())?;
    let n = queries.points_per_view();
    let k = shifts.len() + 1; // the frame as it is first, then the shifts
    let mut acc: BTreeMap<u8, Acc> = BTreeMap::new();
    let (mut q, mut rgb, mut moved) = (Queries::default(), Vec::new(), Vec::new());
    let mut frames = 0;
    for e in (first..(first + count).min(set.len())).filter(|e| split.val.contains(e)) {
        let view = set.episodes[e].view(0).ok_or("no view")?;
        let (sx, sy) = (view.width() as f64, view.height() as f64);
        for t in (0..set.episodes[e].num_steps()).step_by(4) {
            frames += 1;
            rgb_to_f32(
                view.rgb(t).ok_or("step")?,
                view.height(),
                view.width(),
                size,
                size,
                &mut rgb,
            );
            queries.sample(&view, t, query_seed(0, e, t, 0, 0), &mut q)?;
            let (mut gt, mut w) = (Vec::new(), Vec::new());
            queries.ground_truth(&view, t, &q, horizon, &mut gt, &mut w)?;
            let (mut images, mut points) = (Vec::new(), Vec::new());
            push_chw(&rgb, size, size, &mut images);
            points.extend_from_slice(&q.xy);
            for &(dx, dy) in &shifts {
                translate(&rgb, size, dx, dy, &mut moved);
                push_chw(&moved, size, size, &mut images);
                for p in q.xy.chunks_exact(2) {
                    points.push((p[0] + dx as f32 / size as f32).clamp(0.0, 1.0));
                    points.push((p[1] + dy as f32 / size as f32).clamp(0.0, 1.0));
                }
            }
            let image = Tensor::from_vec(images, (k, 3, size, size), &dev)?;
            let pts = Tensor::from_vec(points, (k, n, 2), &dev)?;
            let task = Tensor::zeros((k, pc.task_dim), DType::F32, &dev)?;
            let pred = ck.planner.forward(&image, &pts, &task, false, false)?;
            let pred = pred.tracks.flatten_all()?.to_vec1::<f32>()?;
            // Per group: the centroid's displacement at each of STEPS, in px, for every run
            // (0 = as is) and the truth.
            let mut groups: BTreeMap<u8, Vec<usize>> = BTreeMap::new();
            for (p, &l) in q.labels.iter().enumerate() {
                groups.entry(l).or_default().push(p);
            }
            for (l, members) in groups {
                let centroid_disp = |src: &[f32], run: usize, step: usize| {
                    let (mut x, mut y) = (0.0, 0.0);
                    for &p in &members {
                        let o0 = ((run * horizon) * n + p) * 2;
                        let os = ((run * horizon + step) * n + p) * 2;
                        x += f64::from(src[os] - src[o0]) * sx;
                        y += f64::from(src[os + 1] - src[o0 + 1]) * sy;
                    }
                    (x / members.len() as f64, y / members.len() as f64)
                };
                let a = acc.entry(l).or_default();
                a.n += 1.0;
                for (j, &s) in STEPS.iter().enumerate() {
                    let s = s.min(horizon - 1);
                    let truth = centroid_disp(&gt, 0, s);
                    let plain = centroid_disp(&pred, 0, s);
                    let (mut mx, mut my) = (0.0, 0.0);
                    for run in 1..k {
                        let d = centroid_disp(&pred, run, s);
                        mx += d.0 / (k - 1) as f64;
                        my += d.1 / (k - 1) as f64;
                    }
                    a.plain[j] += (plain.0 - truth.0).powi(2) + (plain.1 - truth.1).powi(2);
                    a.mean[j] += (mx - truth.0).powi(2) + (my - truth.1).powi(2);
                    if j == STEPS.len() - 1 {
                        for (axis, (t, p, m)) in [(truth.0, plain.0, mx), (truth.1, plain.1, my)]
                            .into_iter()
                            .enumerate()
                        {
                            for (g, v) in [(&mut a.gain_plain, p), (&mut a.gain_mean, m)] {
                                g[axis][0] += t;
                                g[axis][1] += t * t;
                                g[axis][2] += v * t;
                                g[axis][3] += v;
                            }
                        }
                    }
                }
            }
        }
    }
    println!(
        "{}: {frames} frames of validation episodes in {first}..{}, {} shifts of {offsets:?} px; \
         RMS px error of the group centroid's displacement, as is / mean over the shifts; \
         gain at t15 per axis (x, y), as is / mean",
        ckpt.display(),
        first + count,
        shifts.len()
    );
    for (l, a) in &acc {
        let name = ck.config.sampling.quota_name(*l).unwrap_or("grid");
        let cells: Vec<String> = (0..3)
            .map(|j| {
                format!(
                    "t{} {:5.2}/{:5.2}",
                    STEPS[j],
                    (a.plain[j] / a.n.max(1.0)).sqrt(),
                    (a.mean[j] / a.n.max(1.0)).sqrt()
                )
            })
            .collect();
        println!(
            "{name:<14} {}  gain x {:.2}/{:.2} y {:.2}/{:.2}",
            cells.join("  "),
            gain(&a.gain_plain[0], a.n),
            gain(&a.gain_mean[0], a.n),
            gain(&a.gain_plain[1], a.n),
            gain(&a.gain_mean[1], a.n)
        );
    }
    Ok(())
}
