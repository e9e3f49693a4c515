//! Issue 12, item 4: the policy's history holds consecutive frames, as the training windows do,
//! whatever the query period s. A real `samtm-service` process serves a checkpoint at s = 1
//! and s = k; its chunks and actions must equal an offline rollout of the same checkpoint: the
//! service's own engine run in-process at every step (so every frame enters the history),
//! ensembled offline with the same period.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::path::Path;

use candle_core::Device;
use samtm_client::{EpisodeOptions, StepResult};
use samtm_models::{Checkpoint, PolicyHistory, Preset, Variant};
use samtm_sampler::{Sampler, Scratch};
use samtm_service::candle_engine::CandleEngine;
use samtm_service::ensembler::{EnsembleParams, Ensembler};
use samtm_service::{query_points, BatchOutput, Engine, EngineInput};
use samtm_shm_schemas::validate;
use samtm_tests::{connect, unique_domain, ServiceProcess, SyntheticEpisode};

const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");
const EPISODE_SEED: u64 = 5;
const SAMPLING_SEED: u64 = 77;
const STEPS: u64 = 20;

/// A samtm-small checkpoint with a 3-step window: with k = 8 and s = 8 the two frames before
/// each query enter the history and the five before them do not.
fn write_checkpoint(dir: &Path) -> (usize, usize) {
    let mut config = Checkpoint::init_random(Preset::SamtmSmall, Variant::Samtm, 21)
        .unwrap()
        .config;
    config.policy.window = 3;
    let ck = Checkpoint::init_with_config(config, 21, &Device::Cpu).unwrap();
    ck.save(dir).unwrap();
    (ck.config.chunk, ck.config.policy.action_dim)
}

/// The engine's chunk (k x A, de-normalised) at every step `run_at` selects, the history
/// receiving only those steps' frames.
fn offline_chunks(dir: &Path, run_at: impl Fn(u64) -> bool) -> Vec<Option<Vec<f32>>> {
    let mut engine = CandleEngine::load(dir, Device::Cpu).unwrap();
    let spec = engine.spec().clone();
    let sampler = Sampler::new(spec.sampling.clone().unwrap()).unwrap();
    let mut scratch = Scratch::new();
    let (views, points) = (spec.views.len(), spec.points_per_view);
    let mut xy = vec![0.0f32; views * points * 2];
    let mut labels = vec![0u8; views * points];
    let mut out = BatchOutput::with_capacity(&spec, 1);
    let mut history = [PolicyHistory::new()];
    let mut ep = SyntheticEpisode::new(EPISODE_SEED, spec.proprio_dim);
    let per_chunk = spec.chunk * spec.action_dim;
    (0..STEPS)
        .map(|t| {
            ep.render(t);
            if !run_at(t) {
                return None;
            }
            let (header, slice) = ep.request(t);
            let step = validate::step(&header, &slice).unwrap();
            query_points::sample(
                &sampler,
                &mut scratch,
                &step,
                SAMPLING_SEED,
                &mut xy,
                &mut labels,
            )
            .unwrap();
            let input = EngineInput {
                step,
                query_points: &xy,
            };
            engine.run(&[input], &mut history, &mut out).unwrap();
            Some(out.chunks[..per_chunk].to_vec())
        })
        .collect()
}

fn serve(domain: &str, name: &str, period: u32, proprio_dim: usize) -> Vec<StepResult> {
    let mut client = connect(domain, name).unwrap();
    client.start_episode(EpisodeOptions {
        seed: SAMPLING_SEED,
        period: Some(period),
        ..Default::default()
    });
    let mut ep = SyntheticEpisode::new(EPISODE_SEED, proprio_dim);
    (0..STEPS)
        .map(|t| {
            assert_eq!(client.next_step(), t);
            ep.render(t);
            let views = ep.views();
            client.step(&ep.observation(&views, false)).unwrap()
        })
        .collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn served_actions_equal_an_offline_rollout_for_s_1_and_s_k() {
    let dir = tempfile::tempdir().unwrap();
    let (k, a) = write_checkpoint(dir.path());
    let every = offline_chunks(dir.path(), |_| true);
    let domain = unique_domain("spacing");
    let _service = ServiceProcess::spawn_with(SERVICE, dir.path(), &domain, "spacing", &[]);
    let decay = samtm_models::CheckpointConfig::read(dir.path())
        .unwrap()
        .ensembling
        .decay as f32;
    let proprio_dim = samtm_tests::proprio_dim();
    for period in [1, k] {
        let served = serve(&domain, "spacing", period as u32, proprio_dim);
        let mut ensembler = Ensembler::new(EnsembleParams {
            chunk: k,
            period,
            action_dim: a,
            decay,
        })
        .unwrap();
        let mut action = vec![0.0f32; a];
        for (t, r) in served.iter().enumerate() {
            let query = t % period == 0;
            assert_eq!(r.model_ran, query, "s={period} step {t}");
            if query {
                let want = every[t].as_ref().unwrap();
                let d = max_diff(&r.chunk, want);
                assert!(d < 1e-4, "s={period} step {t}: chunk differs by {d}");
                ensembler.push(t as u64, want).unwrap();
            }
            ensembler.action(t as u64, &mut action).unwrap();
            let d = max_diff(&r.action, &action);
            assert!(d < 1e-4, "s={period} step {t}: action differs by {d}");
        }
    }
    // What a history of the query frames alone (the service before the fix) gives instead:
    // another chunk at the second query, so the comparison above can fail.
    let queries_only = offline_chunks(dir.path(), |t| t % k as u64 == 0);
    let d = max_diff(
        queries_only[k].as_ref().unwrap(),
        every[k].as_ref().unwrap(),
    );
    assert!(
        d > 1e-3,
        "a history of query frames only gives the same chunk ({d})"
    );
}
