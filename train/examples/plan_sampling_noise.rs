//! How much of the plan summary's error is the draw of the query points: per group of points
//! (gripper, tool, cube on the external view), the RMS pixel error of the group's predicted
//! centroid displacement at horizon steps 4, 8 and 15, for one draw of the points and for the
//! mean over K draws (the planner run K times on the same frame), against the ground truth of
//! the same draws.
//!
//! `cargo run --release -p samtm-train --example plan_sampling_noise -- CHECKPOINT_DIR EPISODE_DIR FIRST COUNT K`
//!
//! Only the episodes of FIRST..FIRST+COUNT in the planner's validation split (`samtm-train
//! planner`'s default: 10 %, seed 0), every 4th step of view 0.

use std::collections::BTreeMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use samtm_models::Checkpoint;
use samtm_train::episodes::EpisodeSet;
use samtm_train::image_ops::{push_chw, rgb_to_f32};
use samtm_train::queries::{query_seed, Queries, QueryBuilder};
use samtm_train::split::split_episodes;

const STEPS: [usize; 3] = [4, 8, 15];

/// Summed squared px errors per horizon step of `STEPS`: one draw, the mean of K draws.
#[derive(Default)]
struct Errors {
    single: [f64; 3],
    single_n: f64,
    mean: [f64; 3],
    mean_n: f64,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: plan_sampling_noise CHECKPOINT_DIR EPISODE_DIR FIRST COUNT K";
    let ckpt = PathBuf::from(args.next().ok_or(usage)?);
    let dir = PathBuf::from(args.next().ok_or(usage)?);
    let first: usize = args.next().ok_or(usage)?.parse()?;
    let count: usize = args.next().ok_or(usage)?.parse()?;
    let draws: usize = args.next().ok_or(usage)?.parse()?;
    let dev = Device::Cpu;
    let ck = Checkpoint::load(&ckpt, &dev)?;
    let pc = &ck.config.planner;
    let (size, horizon) = (pc.image_size, pc.horizon);
    let set = EpisodeSet::open_dir(&dir, None)?;
    let split = split_episodes(set.len(), 0.1, 0);
    let mut queries = QueryBuilder::new(ck.config.sampling.clone())?;
    let n = queries.points_per_view();
    let mut acc: BTreeMap<u8, Errors> = BTreeMap::new();
    let (mut q, mut rgb) = (Queries::default(), Vec::new());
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
            let (mut images, mut points, mut gt, mut w, mut labels) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for k in 0..draws {
                push_chw(&rgb, size, size, &mut images);
                queries.sample(&view, t, query_seed(0, e, t, 0, k as u32), &mut q)?;
                points.extend_from_slice(&q.xy);
                labels.push(q.labels.clone());
                queries.ground_truth(&view, t, &q, horizon, &mut gt, &mut w)?;
            }
            let image = Tensor::from_vec(images, (draws, 3, size, size), &dev)?;
            let pts = Tensor::from_vec(points, (draws, n, 2), &dev)?;
            let task = Tensor::zeros((draws, pc.task_dim), DType::F32, &dev)?;
            let pred = ck.planner.forward(&image, &pts, &task, false, false)?;
            let pred = pred.tracks.flatten_all()?.to_vec1::<f32>()?;
            // Per group and draw: the centroid's displacement at each of STEPS, predicted
            // and true, in px.
            let mut disp: BTreeMap<u8, Vec<[[f64; 4]; 3]>> = BTreeMap::new();
            for (k, lab) in labels.iter().enumerate() {
                let mut sums: BTreeMap<u8, ([[f64; 4]; 3], f64)> = BTreeMap::new();
                for (p, &l) in lab.iter().enumerate() {
                    let entry = sums.entry(l).or_insert(([[0.0; 4]; 3], 0.0));
                    entry.1 += 1.0;
                    let at = |src: &[f32], step: usize| {
                        let o = ((k * horizon + step) * n + p) * 2;
                        (f64::from(src[o]) * sx, f64::from(src[o + 1]) * sy)
                    };
                    for (j, &s) in STEPS.iter().enumerate() {
                        let s = s.min(horizon - 1);
                        let (p0, ps) = (at(&pred, 0), at(&pred, s));
                        let (g0, gs) = (at(&gt, 0), at(&gt, s));
                        let d = &mut entry.0[j];
                        d[0] += ps.0 - p0.0;
                        d[1] += ps.1 - p0.1;
                        d[2] += gs.0 - g0.0;
                        d[3] += gs.1 - g0.1;
                    }
                }
                for (l, (mut d, c)) in sums {
                    d.iter_mut().flatten().for_each(|x| *x /= c);
                    disp.entry(l).or_default().push(d);
                }
            }
            for (l, per_draw) in disp {
                let errors = acc.entry(l).or_default();
                let mut mean = [[0.0; 4]; 3];
                for d in &per_draw {
                    for j in 0..3 {
                        let sq = (d[j][0] - d[j][2]).powi(2) + (d[j][1] - d[j][3]).powi(2);
                        errors.single[j] += sq;
                        for c in 0..4 {
                            mean[j][c] += d[j][c] / per_draw.len() as f64;
                        }
                    }
                    errors.single_n += 1.0;
                }
                for (sum, m) in errors.mean.iter_mut().zip(&mean) {
                    *sum += (m[0] - m[2]).powi(2) + (m[1] - m[3]).powi(2);
                }
                errors.mean_n += 1.0;
            }
        }
    }
    println!(
        "{}: {frames} frames of validation episodes in {first}..{}, {draws} draws each; \
         RMS px error of the group centroid's displacement, one draw / mean of {draws}",
        ckpt.display(),
        first + count
    );
    for (l, e) in &acc {
        let name = ck.config.sampling.quota_name(*l).unwrap_or("grid");
        let cells: Vec<String> = (0..3)
            .map(|j| {
                format!(
                    "t{} {:5.2}/{:5.2}",
                    STEPS[j],
                    (e.single[j] / e.single_n.max(1.0)).sqrt(),
                    (e.mean[j] / e.mean_n.max(1.0)).sqrt()
                )
            })
            .collect();
        println!("{name:<14} {}", cells.join("  "));
    }
    Ok(())
}
