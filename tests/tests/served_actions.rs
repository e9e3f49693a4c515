//! What the service does around the network (issue 15): de-normalisation without a clamp in
//! normalised units, the clamp to the action space, the quaternion's sign, the ensembling
//! decay's range and the check of its own outputs. Real `samtm-service` processes on
//! checkpoints written to disk, real clients over shared memory.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::path::Path;

use candle_core::{Device, Tensor};
use samtm_client::{EpisodeOptions, StepError, StepResult};
use samtm_models::{
    save_parts, ActionSpace, Checkpoint, CheckpointConfig, Preset, QuaternionSpec, Stats, Variant,
};
use samtm_tests::{connect, unique_domain, ServiceProcess, SyntheticEpisode};

const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");
const HEAD_W: &str = "policy_head.net.4.weight";
const HEAD_B: &str = "policy_head.net.4.bias";

/// A samtm-small checkpoint whose config is changed by `edit` and whose last policy layer is
/// replaced: weights `head_scale` x the random ones, bias `bias` (normalised units).
fn write_checkpoint(
    dir: &Path,
    edit: impl FnOnce(&mut CheckpointConfig),
    head_scale: f64,
    bias: &[f32],
) {
    let ck = Checkpoint::init_random(Preset::SamtmSmall, Variant::Samtm, 11).unwrap();
    let mut config = ck.config.clone();
    edit(&mut config);
    let mut policy = ck.policy_tensors().clone();
    let w = (policy[HEAD_W].clone() * head_scale).unwrap();
    policy.insert(HEAD_W.into(), w);
    // The head's outputs are the k x A chunk, row-major: the same bias for every row.
    let tiled: Vec<f32> = bias.repeat(config.chunk);
    policy.insert(
        HEAD_B.into(),
        Tensor::from_slice(&tiled, tiled.len(), &Device::Cpu).unwrap(),
    );
    save_parts(dir, &config, ck.planner_tensors(), &policy).unwrap();
}

fn steps(
    client: &mut samtm_client::Client,
    ep: &mut SyntheticEpisode,
    n: u64,
    proprio: impl Fn(&mut [f32]),
) -> Vec<Result<StepResult, StepError>> {
    (0..n)
        .map(|_| {
            let t = client.next_step();
            ep.render(t);
            let mut ep2 = ep.clone();
            proprio(ep2.proprio_mut());
            let views = ep2.views();
            client.step(&ep2.observation(&views, false))
        })
        .collect()
}

#[test]
fn actions_beyond_one_std_are_served_unchanged_and_clamped_only_to_the_action_space() {
    let dir = tempfile::tempdir().unwrap();
    let a = 7;
    // Normalised outputs 10, -10, 20 and 0.5 with std 0.1 are the actions 1.0, -1.0, 2.0
    // and 0.05: the first two lie ten stds from the mean. The old clamp to [-1, 1] in
    // normalised units served 0.1, -0.1, 0.1 and 0.05.
    let bias = [10.0f32, -10.0, 20.0, 0.5, 0.0, 0.0, 10.0];
    write_checkpoint(
        dir.path(),
        |c| {
            c.normalization.actions = Stats {
                mean: vec![0.0; a],
                std: vec![0.1; a],
            };
            c.action_space = Some(ActionSpace {
                control_mode: "pd_ee_delta_pose".into(),
                low: vec![-1.0; a],
                high: vec![1.0; a],
            });
        },
        0.0,
        &bias,
    );
    let domain = unique_domain("clamp");
    let _service = ServiceProcess::spawn_with(SERVICE, dir.path(), &domain, "clamp", &[]);
    let mut client = connect(&domain, "clamp").unwrap();
    let mut ep = SyntheticEpisode::new(1, 9);
    let served = steps(&mut client, &mut ep, 3, |_| {});
    let want = [1.0f32, -1.0, 1.0, 0.05, 0.0, 0.0, 1.0]; // 2.0 clamped to the space's 1.0
    for r in served {
        let r = r.unwrap();
        for (j, (got, w)) in r.action.iter().zip(want).enumerate() {
            assert!((got - w).abs() < 1e-5, "dim {j}: served {got}, want {w}");
        }
        // The chunk is the de-normalised, clamped one as well.
        assert!((r.chunk[2] - 1.0).abs() < 1e-5 && (r.chunk[0] - 1.0).abs() < 1e-5);
    }
}

#[test]
fn q_and_minus_q_give_the_same_served_action() {
    let dir = tempfile::tempdir().unwrap();
    write_checkpoint(
        dir.path(),
        |c| {
            // The quaternion statistics of the shipped checkpoint (a flipped pose normalised
            // to about -15 before the fix).
            c.normalization.proprio[0] = Stats {
                mean: vec![-0.1, -0.15, 0.14, 0.0, 0.99, 0.0, 0.0],
                std: vec![0.12, 0.08, 0.13, 0.01, 0.127, 0.01, 0.01],
            };
            c.proprio_quaternion = Some(QuaternionSpec::panda_tcp());
        },
        1.0,
        &[0.0; 7],
    );
    let domain = unique_domain("quat");
    let _service = ServiceProcess::spawn_with(SERVICE, dir.path(), &domain, "quat", &[]);
    let pose = |flip: f32| {
        move |p: &mut [f32]| {
            p[..7].copy_from_slice(&[-0.1, -0.15, 0.14, 0.02, 0.99, -0.05, 0.01]);
            p[3..7].iter_mut().for_each(|x| *x *= flip);
        }
    };
    let run = |flip: f32| -> Vec<Vec<f32>> {
        let mut client = connect(&domain, "quat").unwrap();
        let mut ep = SyntheticEpisode::new(4, 9);
        steps(&mut client, &mut ep, 4, pose(flip))
            .into_iter()
            .map(|r| r.unwrap().action)
            .collect()
    };
    let (plus, minus) = (run(1.0), run(-1.0));
    assert_eq!(plus, minus, "q and -q are the same pose");
}

#[test]
fn decays_and_chunks_out_of_range_are_refused_and_in_range_extremes_stay_finite() {
    let domain = unique_domain("decay");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "decay", &[]);
    let mut client = connect(&domain, "decay").unwrap();
    let k = CheckpointConfig::read(samtm_tests::checkpoint())
        .unwrap()
        .chunk as u32;
    let mut ep = SyntheticEpisode::new(2, samtm_tests::proprio_dim());
    // -50 gave NaN actions answered as Ok (issue 15).
    for decay in [-50.0f32, 50.0, 10.5, -10.5, f32::NAN] {
        client.start_episode(EpisodeOptions {
            decay: Some(decay),
            ..Default::default()
        });
        let r = steps(&mut client, &mut ep, 1, |_| {}).remove(0);
        assert!(
            matches!(r, Err(StepError::InvalidInput(_))),
            "decay {decay}: {r:?}"
        );
    }
    for (chunk, decay) in [(1, 10.0f32), (k, -10.0), (k, 10.0), (k, 0.0), (2, -10.0)] {
        client.start_episode(EpisodeOptions {
            chunk: Some(chunk),
            decay: Some(decay),
            ..Default::default()
        });
        for r in steps(&mut client, &mut ep, 2 * k as u64 + 1, |_| {}) {
            let r = r.unwrap_or_else(|e| panic!("k={chunk} m={decay}: {e}"));
            assert!(
                r.action.iter().chain(&r.chunk).all(|v| v.is_finite()),
                "k={chunk} m={decay}: {:?}",
                r.action
            );
        }
    }
    client.start_episode(EpisodeOptions {
        chunk: Some(k + 1),
        ..Default::default()
    });
    let r = steps(&mut client, &mut ep, 1, |_| {}).remove(0);
    assert!(matches!(r, Err(StepError::InvalidInput(_))), "{r:?}");
}

#[test]
fn a_model_that_outputs_nan_is_an_error_never_an_ok_reply() {
    let dir = tempfile::tempdir().unwrap();
    let mut bias = [0.0f32; 7];
    bias[3] = f32::NAN;
    write_checkpoint(dir.path(), |_| {}, 1.0, &bias);
    let domain = unique_domain("nan");
    let _service = ServiceProcess::spawn_with(SERVICE, dir.path(), &domain, "nan", &[]);
    let mut client = connect(&domain, "nan").unwrap();
    let mut ep = SyntheticEpisode::new(3, 9);
    for r in steps(&mut client, &mut ep, 3, |_| {}) {
        assert!(matches!(r, Err(StepError::Internal(_))), "{r:?}");
    }
    // The service is still there for the next client.
    assert!(client.health().is_ok());
}
