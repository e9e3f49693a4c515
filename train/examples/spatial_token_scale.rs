//! How much of the images reaches the temporal transformer: for a checkpoint, the spatial
//! token's mean over frames against its change from frame to frame, next to the other tokens.
//!
//! The temporal transformer's pre-norm LayerNorm divides each token by its spread over the
//! feature dims, so a token whose input-independent offset is a hundred times its change with
//! the images passes about a hundredth of that change on (findings.md, session 10).
//!
//! Frames: uniform noise, or with an episode folder every fifth step of its first episodes,
//! resized to the network's input (the views in the checkpoint's order); the tracks and the proprio are the same
//! random values for every frame, so only the images differ.
//!
//! `cargo run --release -p samtm-train --example spatial_token_scale -- CHECKPOINT_DIR [FRAMES [EPISODE_DIR]]`

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, IndexOp, Tensor};
use samtm_models::{Checkpoint, PolicyStepInput};
use samtm_train::episodes::EpisodeSet;
use samtm_train::image_ops::{push_chw, rgb_to_f32};

/// `frames` frames per view (B, 3, H, W) in 0..255 at the network's size: every fifth step of
/// the folder's episodes (in file-name order) until enough are taken.
fn real_frames(
    dir: &Path,
    frames: usize,
    views: &[String],
    size: usize,
) -> Result<Vec<Tensor>, Box<dyn std::error::Error>> {
    let set = EpisodeSet::open_dir(dir, None)?;
    let mut per_view: Vec<Vec<f32>> = vec![Vec::new(); views.len()];
    let (mut taken, mut rgb) = (0, Vec::new());
    'episodes: for ep in &set.episodes {
        for t in (0..ep.num_steps()).step_by(5) {
            for (v, name) in views.iter().enumerate() {
                let view = ep
                    .view_by_name(name)
                    .ok_or(format!("{}: no view {name}", ep.path().display()))?;
                let src = view.rgb(t).ok_or("step out of range")?;
                rgb_to_f32(src, view.height(), view.width(), size, size, &mut rgb);
                push_chw(&rgb, size, size, &mut per_view[v]);
            }
            taken += 1;
            if taken == frames {
                break 'episodes;
            }
        }
    }
    per_view
        .into_iter()
        .map(|d| Ok(Tensor::from_vec(d, (taken, 3, size, size), &Device::Cpu)?))
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .ok_or("usage: spatial_token_scale CHECKPOINT_DIR [FRAMES]")?,
    );
    let frames: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(16);
    let episodes = args.next().map(PathBuf::from);
    let dev = Device::Cpu;
    let ck = Checkpoint::load(&dir, &dev)?;
    let cfg = ck.policy.config().clone();
    let (images, source) = match &episodes {
        Some(ep) => {
            let names: Vec<String> = ck.config.views.iter().map(|v| v.name.clone()).collect();
            (
                real_frames(ep, frames.max(2), &names, cfg.image_size)?,
                format!("frames of {}", ep.display()),
            )
        }
        None => {
            let b = frames.max(2);
            let noise = (0..cfg.num_views)
                .map(|_| Tensor::rand(0f32, 255f32, (b, 3, cfg.image_size, cfg.image_size), &dev))
                .collect::<candle_core::Result<Vec<_>>>()?;
            (noise, "noise frames".to_string())
        }
    };
    let b = images[0].dim(0)?;
    // One set of tracks and proprio, repeated over the frames.
    let same = |t: Tensor| -> candle_core::Result<Tensor> {
        let mut dims = t.dims().to_vec();
        dims[0] = b;
        t.broadcast_as(dims)?.contiguous()
    };
    let tracks = (0..cfg.num_views)
        .map(|v| {
            same(Tensor::rand(
                0f32,
                1f32,
                (1, cfg.horizon, cfg.points_of_view(v), 2),
                &dev,
            )?)
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    let proprio = cfg
        .proprio_dims
        .iter()
        .map(|&d| same(Tensor::randn(0f32, 1f32, (1, d), &dev)?))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let task = Tensor::zeros((b, cfg.task_dim), DType::F32, &dev)?;
    let tokens = ck.policy.step_tokens(&PolicyStepInput {
        images: &images,
        tracks: &tracks,
        proprio: &proprio,
        task: &task,
    })?;
    let spatial = ck.policy.spatial_token_index();
    println!("{}: {b} {source}, same tracks and proprio", dir.display());
    println!("token      |mean| rms   change rms   change/mean");
    for k in 0..tokens.dim(1)? {
        let t = tokens.i((.., k, ..))?; // (B, tw)
        let mean = t.mean_keepdim(0)?;
        let mean_rms = mean.sqr()?.mean_all()?.sqrt()?.to_scalar::<f32>()?;
        let change_rms = t
            .broadcast_sub(&mean)?
            .sqr()?
            .mean_all()?
            .sqrt()?
            .to_scalar::<f32>()?;
        let name = match k {
            0 => "action cls".to_string(),
            k if k == spatial => "spatial".to_string(),
            k if k < spatial => "text".to_string(),
            k => format!("proprio {}", k - spatial - 1),
        };
        println!(
            "{name:<10} {mean_rms:>12.4} {change_rms:>12.4} {:>13.2e}",
            change_rms / mean_rms.max(1e-12)
        );
    }
    Ok(())
}
