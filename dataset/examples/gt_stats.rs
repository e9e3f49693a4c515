//! Prints how far sampled query points are from the tracked point whose track they take
//! (pixels), per class, over every step of the given episodes.
//!
//! `cargo run --release -p samtm-dataset --example gt_stats -- FILE...`

use anyhow::Result;
use samtm_dataset::{
    ground_truth_track, Episode, GtSource, Sampler, SamplingConfig, Scratch, ViewRole,
};
use samtm_sampler::derive_seed;

fn main() -> Result<()> {
    let sampler = Sampler::new(SamplingConfig::pull_cube_tool())?;
    let p = sampler.points_per_view();
    let (mut xy, mut cls) = (vec![0.0f32; 2 * p], vec![0u8; p]);
    let (mut gt, mut vis) = (vec![0.0f32; 2 * 16], vec![0u8; 16]);
    let mut scratch = Scratch::new();
    let mut dists: Vec<Vec<f32>> = vec![Vec::new(); 256];
    let mut unmatched = 0usize;
    for (e, file) in std::env::args().skip(1).enumerate() {
        let ep = Episode::open(&file)?;
        for view in ep.views().filter(|v| v.meta().role == ViewRole::External) {
            for t in 0..view.num_steps() {
                let Some(map) = view.label_map(t) else {
                    continue;
                };
                let seed = derive_seed(0, &[e as u64, t as u64]);
                sampler.sample_view(
                    view.meta().role,
                    &map,
                    seed,
                    &mut scratch,
                    &mut xy,
                    &mut cls,
                )?;
                for i in 0..p {
                    let q = [xy[2 * i], xy[2 * i + 1]];
                    match ground_truth_track(&view, t, q, cls[i], 16, &mut gt, &mut vis)? {
                        GtSource::Nearest { distance_px, .. } => {
                            dists[usize::from(cls[i])].push(distance_px)
                        }
                        GtSource::Unmatched => unmatched += 1,
                        GtSource::Background => {}
                    }
                }
            }
        }
    }
    for (label, d) in dists.iter_mut().enumerate().filter(|(_, d)| !d.is_empty()) {
        d.sort_by(f32::total_cmp);
        let q = |f: f64| d[((d.len() - 1) as f64 * f) as usize];
        println!(
            "class {label}: {} queries, distance px median {:.2} p90 {:.2} p99 {:.2} max {:.2}",
            d.len(),
            q(0.5),
            q(0.9),
            q(0.99),
            q(1.0)
        );
    }
    println!("unmatched queries: {unmatched}");
    Ok(())
}
