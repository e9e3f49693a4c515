//! Issue 12, item 5: a step whose answer came after the client's timeout can be sent again
//! with the same index. A real `samtm-service` process is stopped (SIGSTOP) while a step is
//! on its way, so the client times out; the resend then gets `StepRunning` while the first
//! copy of the step is still queued, and a copy of the first answer (`replayed`) once it has
//! been answered. The answers equal those of a session that never timed out, and the next
//! step continues the episode as if nothing happened.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::time::{Duration, Instant};

use samtm_client::{Client, ClientConfig, ClientWait, EpisodeOptions, StepError, StepResult};
use samtm_shm_schemas::Metric;
use samtm_tests::{proprio_dim, unique_domain, ServiceProcess, SyntheticEpisode};

const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");
const SEED: u64 = 11;

fn client(domain: &str, timeout: Duration) -> Client {
    Client::connect(ClientConfig {
        name: "resend".to_owned(),
        domain: Some(domain.to_owned()),
        connect_timeout: Duration::from_secs(60),
        request_timeout: timeout,
        wait: ClientWait::Blocking,
        ..ClientConfig::default()
    })
    .unwrap()
}

/// Every step queries the model, so a step's answer is computed, never read from a chunk.
fn start(c: &mut Client) {
    c.start_episode(EpisodeOptions {
        seed: SEED,
        period: Some(1),
        ..Default::default()
    });
}

fn step(c: &mut Client, ep: &mut SyntheticEpisode, t: u64) -> Result<StepResult, StepError> {
    ep.render(t);
    let views = ep.views();
    c.step(&ep.observation(&views, false))
}

fn assert_same_answer(got: &StepResult, want: &StepResult) {
    assert_eq!(got.step_index, want.step_index);
    for (g, w) in got.chunk.iter().zip(&want.chunk) {
        assert!((g - w).abs() < 1e-5, "chunk {g} vs {w}");
    }
    for (g, w) in got.action.iter().zip(&want.action) {
        assert!((g - w).abs() < 1e-5, "action {g} vs {w}");
    }
}

#[test]
fn a_timed_out_step_is_resent_and_answered_once() {
    let domain = unique_domain("resend");
    let service = ServiceProcess::spawn(SERVICE, &domain, "resend", &[]);
    let proprio = proprio_dim();

    // The reference: the same episode, never interrupted.
    let mut reference = client(&domain, Duration::from_secs(30));
    start(&mut reference);
    let mut ep = SyntheticEpisode::new(SEED, proprio);
    let want: Vec<StepResult> = (0..3)
        .map(|t| step(&mut reference, &mut ep, t).unwrap())
        .collect();
    reference.end_session().unwrap();

    let mut c = client(&domain, Duration::from_millis(300));
    start(&mut c);
    let mut ep = SyntheticEpisode::new(SEED, proprio);
    c.set_request_timeout(Duration::from_secs(30));
    assert_same_answer(&step(&mut c, &mut ep, 0).unwrap(), &want[0]);

    // Step 1 reaches a stopped service: the client gives up, the step stays in its queue.
    c.set_request_timeout(Duration::from_millis(300));
    service.pause();
    let timed_out = step(&mut c, &mut ep, 1);
    assert!(
        matches!(timed_out, Err(StepError::Timeout(_))),
        "{timed_out:?}"
    );
    assert_eq!(c.next_step(), 1, "a timed-out step is not counted");
    // The resend joins it in the queue; the service wakes with both there and answers the
    // second with StepRunning while the first is queued.
    c.set_request_timeout(Duration::from_secs(30));
    let resend = std::thread::scope(|scope| {
        scope.spawn(|| {
            std::thread::sleep(Duration::from_millis(300));
            service.signal(libc::SIGCONT);
        });
        step(&mut c, &mut ep, 1)
    });
    service.signal(libc::SIGCONT);
    assert!(
        matches!(&resend, Err(StepError::StepRunning(m)) if m.contains("send it again")),
        "{resend:?}"
    );

    // Sent again once it has been answered: a copy of that answer.
    let deadline = Instant::now() + Duration::from_secs(30);
    let replayed = loop {
        match step(&mut c, &mut ep, 1) {
            Err(StepError::StepRunning(_)) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(20))
            }
            other => break other.unwrap(),
        }
    };
    assert!(replayed.replayed && replayed.model_ran, "{replayed:?}");
    assert_same_answer(&replayed, &want[1]);

    // The episode goes on as if nothing happened: the history holds step 1's frame once.
    let next = step(&mut c, &mut ep, 2).unwrap();
    assert!(!next.replayed);
    assert_same_answer(&next, &want[2]);
    assert!(c.health().unwrap().get(Metric::Replays) >= 1);
}
