//! A client process that is stopped and continued (SIGSTOP / SIGCONT: a benchmark pausing a
//! simulator, a debugger, `kill -STOP`) while it waits for an answer goes on waiting. Linux
//! makes the blocking wait return EINTR after such a stop even without a handler; the clients
//! used to fail the step with an iceoryx2 error (a paused evaluation died of it). The service is
//! stopped first so that the client is surely in its wait when this test process is stopped;
//! a shell outside the process stops and continues it twice, then continues the service.
//! One test in its own binary: stopping the process stops every thread in it.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::process::Command;
use std::time::Duration;

use samtm_client::{Client, ClientConfig, ClientWait, EpisodeOptions};
use samtm_tests::{proprio_dim, unique_domain, ServiceProcess, SyntheticEpisode};

const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");

#[test]
fn a_client_stopped_and_continued_mid_wait_gets_its_answer() {
    let domain = unique_domain("signals");
    let service = ServiceProcess::spawn(SERVICE, &domain, "signals", &[]);
    let mut c = Client::connect(ClientConfig {
        name: "signals".to_owned(),
        domain: Some(domain.clone()),
        connect_timeout: Duration::from_secs(60),
        request_timeout: Duration::from_secs(30),
        wait: ClientWait::Blocking,
        ..ClientConfig::default()
    })
    .unwrap();
    c.start_episode(EpisodeOptions {
        seed: 3,
        period: Some(1),
        ..Default::default()
    });
    let mut ep = SyntheticEpisode::new(3, proprio_dim());
    ep.render(0);
    c.step(&ep.observation(&ep.views(), false)).unwrap();

    service.pause();
    let (me, svc) = (std::process::id(), service.pid());
    let mut shell = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "for i in 1 2; do sleep 0.3; kill -STOP {me}; sleep 0.1; kill -CONT {me}; done; \
             sleep 0.3; kill -CONT {svc}"
        ))
        .spawn()
        .unwrap();
    ep.render(1);
    let answer = c.step(&ep.observation(&ep.views(), false));
    let shell_ok = shell.wait().unwrap().success();
    assert!(shell_ok, "the signalling shell failed");
    let answer = answer.expect("the step fails after SIGSTOP / SIGCONT of the client");
    assert_eq!(answer.step_index, 1);
}
