//! How well a checkpoint's planner knows where its query points are now and will be: per class
//! of point (gripper, tool, cube, grid), the RMS pixel error of the predicted track at each
//! horizon step against the ground truth, beside "points stand still", on the given episodes.
//!
//! Step 0 is the query point itself in the ground truth, so its error is what the policy's
//! head loses of the current positions by reading them through the planner.
//!
//! Per class it also prints how much of the true displacement the prediction carries, per image
//! axis at steps 4 and 15: the slope of the predicted displacement from the query point on the
//! true one (1: calibrated; below 1: the plan shrinks the motion towards none, as a regression
//! under uncertainty does, and a head that follows it reaches short; "-" where the points move
//! less than 0.5 px rms).
//!
//! `cargo run --release -p samtm-train --example planner_track_error -- CHECKPOINT_DIR EPISODE_DIR FIRST COUNT [train|val]`
//!
//! With `train` or `val`, only the episodes of FIRST..FIRST+COUNT on that side of the planner's
//! own split (`samtm-train planner`'s default: 10 % validation, seed 0, over all episodes of
//! EPISODE_DIR): how much better the planner knows the videos it was trained on.

use std::collections::BTreeMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use samtm_models::Checkpoint;
use samtm_train::episodes::EpisodeSet;
use samtm_train::image_ops::{push_chw, rgb_to_f32};
use samtm_train::queries::{query_seed, Queries, QueryBuilder};
use samtm_train::split::split_episodes;

/// Per horizon step: summed squared px error of the planner, of "standing still", and weight.
#[derive(Default)]
struct Errors {
    planner: Vec<f64>,
    still: Vec<f64>,
    weight: Vec<f64>,
    /// Per horizon step and image axis: summed weight * predicted * true displacement, and
    /// weight * true displacement squared (in px).
    cross: Vec<[f64; 2]>,
    true_sq: Vec<[f64; 2]>,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: planner_track_error CHECKPOINT_DIR EPISODE_DIR FIRST COUNT";
    let ckpt = PathBuf::from(args.next().ok_or(usage)?);
    let dir = PathBuf::from(args.next().ok_or(usage)?);
    let first: usize = args.next().ok_or(usage)?.parse()?;
    let count: usize = args.next().ok_or(usage)?.parse()?;
    let side = args.next();
    let dev = Device::Cpu;
    let ck = Checkpoint::load(&ckpt, &dev)?;
    let pc = &ck.config.planner;
    let (size, horizon) = (pc.image_size, pc.horizon);
    let set = EpisodeSet::open_dir(&dir, None)?;
    let split = split_episodes(set.len(), 0.1, 0);
    let chosen = |e: usize| match side.as_deref() {
        Some("train") => split.train.contains(&e),
        Some("val") => split.val.contains(&e),
        _ => true,
    };
    let mut queries = QueryBuilder::new(ck.config.sampling.clone())?;
    let n = queries.points_per_view();
    let mut acc: BTreeMap<(usize, u8), Errors> = BTreeMap::new();
    let (mut q, mut rgb) = (Queries::default(), Vec::new());
    let mut used = 0;
    for e in (first..(first + count).min(set.len())).filter(|&e| chosen(e)) {
        used += 1;
        let ep = &set.episodes[e];
        for v in 0..ep.num_views() {
            let view = ep.view(v).ok_or("no view")?;
            let (mut images, mut points, mut gt, mut w, mut labels) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
            // every 4th step (the frames of one episode are alike)
            let steps: Vec<usize> = (0..ep.num_steps()).step_by(4).collect();
            for &t in &steps {
                rgb_to_f32(
                    view.rgb(t).ok_or("step")?,
                    view.height(),
                    view.width(),
                    size,
                    size,
                    &mut rgb,
                );
                push_chw(&rgb, size, size, &mut images);
                queries.sample(&view, t, query_seed(0, e, t, v, 0), &mut q)?;
                points.extend_from_slice(&q.xy);
                labels.push(q.labels.clone());
                queries.ground_truth(&view, t, &q, horizon, &mut gt, &mut w)?;
            }
            let b = steps.len();
            let image = Tensor::from_vec(images, (b, 3, size, size), &dev)?;
            let pts = Tensor::from_vec(points.clone(), (b, n, 2), &dev)?;
            let task = Tensor::zeros((b, pc.task_dim), DType::F32, &dev)?;
            let pred = ck.planner.forward(&image, &pts, &task, false, false)?;
            let pred = pred.tracks.flatten_all()?.to_vec1::<f32>()?;
            let (sx, sy) = (view.width() as f64, view.height() as f64);
            for (i, lab) in labels.iter().enumerate() {
                for (p, &l) in lab.iter().enumerate() {
                    let weight = f64::from(w[i * n + p]);
                    let entry = acc.entry((v, l)).or_insert_with(|| Errors {
                        planner: vec![0.0; horizon],
                        still: vec![0.0; horizon],
                        weight: vec![0.0; horizon],
                        cross: vec![[0.0; 2]; horizon],
                        true_sq: vec![[0.0; 2]; horizon],
                    });
                    for k in 0..horizon {
                        let o = ((i * horizon + k) * n + p) * 2;
                        let (gx, gy) = (f64::from(gt[o]), f64::from(gt[o + 1]));
                        let (px, py) = (f64::from(pred[o]), f64::from(pred[o + 1]));
                        let (qx, qy) = (
                            f64::from(points[(i * n + p) * 2]),
                            f64::from(points[(i * n + p) * 2 + 1]),
                        );
                        entry.planner[k] +=
                            weight * (((px - gx) * sx).powi(2) + ((py - gy) * sy).powi(2));
                        entry.still[k] +=
                            weight * (((qx - gx) * sx).powi(2) + ((qy - gy) * sy).powi(2));
                        entry.weight[k] += weight;
                        let (dg, dp) = (
                            [(gx - qx) * sx, (gy - qy) * sy],
                            [(px - qx) * sx, (py - qy) * sy],
                        );
                        for a in 0..2 {
                            entry.cross[k][a] += weight * dp[a] * dg[a];
                            entry.true_sq[k][a] += weight * dg[a] * dg[a];
                        }
                    }
                }
            }
        }
    }
    println!(
        "{}: episodes {first}..{} ({used} of them, {}), RMS error in px (planner / still)",
        ckpt.display(),
        first + count,
        side.as_deref().unwrap_or("all")
    );
    for (
        (v, l),
        Errors {
            planner: p,
            still: s,
            weight: w,
            cross,
            true_sq,
        },
    ) in &acc
    {
        let name = ck.config.sampling.quota_name(*l).unwrap_or("grid");
        let cell = |k: usize| {
            format!(
                "{:5.2}/{:5.2}",
                (p[k] / w[k].max(1e-9)).sqrt(),
                (s[k] / w[k].max(1e-9)).sqrt()
            )
        };
        println!(
            "view {v} {name:<14} t0 {}  t4 {}  t8 {}  t15 {}",
            cell(0),
            cell(4.min(horizon - 1)),
            cell(8.min(horizon - 1)),
            cell(horizon - 1)
        );
        let slope = |k: usize| {
            let k = k.min(horizon - 1);
            // Points that hardly move in a view (the wrist camera's own fingers) have no slope.
            let f = |a: usize| {
                if true_sq[k][a] / w[k].max(1e-9) < 0.25 {
                    "   -".to_string()
                } else {
                    format!("{:.2}", cross[k][a] / true_sq[k][a])
                }
            };
            format!("x {} y {}", f(0), f(1))
        };
        println!(
            "       {:<14} predicted / true displacement: t4 {}  t15 {}",
            "",
            slope(4),
            slope(horizon - 1)
        );
    }
    Ok(())
}
