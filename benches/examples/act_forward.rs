//! Runs one ACT folder's forward pass N times (for `perf record`): act_forward DIR [N].
use samtm_models::act::{ActImage, ActObservation, ActPolicy};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(args.next().unwrap_or_default());
    let n: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(3);
    let policy = ActPolicy::load(&dir, &candle_core::Device::Cpu)?;
    let c = policy.config();
    let pixels: Vec<Vec<u8>> = c
        .cameras
        .iter()
        .map(|cam| vec![128u8; cam.height * cam.width * 3])
        .collect();
    let images: Vec<ActImage> = c
        .cameras
        .iter()
        .zip(&pixels)
        .map(|(cam, p)| ActImage {
            rgb: p,
            height: cam.height,
            width: cam.width,
        })
        .collect();
    let state = vec![0.0f32; c.state_dim.unwrap_or(0)];
    let obs = [ActObservation {
        images: &images,
        state: &state,
        env_state: &[],
    }];
    let mut out = Vec::new();
    for _ in 0..n {
        let t0 = std::time::Instant::now();
        policy.predict_chunks(&obs, &mut out)?;
        println!("{:.1} ms", t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(())
}
