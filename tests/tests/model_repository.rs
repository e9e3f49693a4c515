//! Issue 12, item 3: a model repository. A real `samtm-service serve --models DIR` process
//! serves two checkpoints by name; each session gets the model it named (its answers equal a
//! service serving that checkpoint alone), an unknown name is refused with the names there
//! are. Then one model's folder is replaced and the service gets SIGHUP: a session open on the
//! old version finishes on it, new sessions get the new one, and no request fails.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::path::Path;
use std::time::{Duration, Instant};

use samtm_client::{Client, EpisodeOptions, Metric, ModelName, StepError};
use samtm_models::{Checkpoint, Preset, Variant};
use samtm_tests::{connect, proprio_dim_of, unique_domain, ServiceProcess, SyntheticEpisode};

const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");
const SEED: u64 = 9;

fn write_checkpoint(dir: &Path, seed: u64) {
    Checkpoint::init_random(Preset::SamtmSmall, Variant::Samtm, seed)
        .unwrap()
        .save(dir)
        .unwrap();
}

/// A session on `model` (None: the default), stepping the same synthetic episode.
struct Episode {
    client: Client,
    ep: SyntheticEpisode,
}

impl Episode {
    fn start(domain: &str, name: &str, model: Option<&str>, proprio: usize) -> Self {
        let mut client = connect(domain, name).unwrap();
        client.start_episode(EpisodeOptions {
            seed: SEED,
            period: Some(1),
            model: model.map(|m| ModelName::new(m).unwrap()),
            ..Default::default()
        });
        Self {
            client,
            ep: SyntheticEpisode::new(SEED, proprio),
        }
    }

    /// The chunks of the next `n` steps.
    fn steps(&mut self, n: usize) -> Vec<Vec<f32>> {
        (0..n)
            .map(|_| {
                self.ep.render(self.client.next_step());
                let views = self.ep.views();
                self.client
                    .step(&self.ep.observation(&views, false))
                    .unwrap()
                    .chunk
            })
            .collect()
    }
}

fn same(a: &[Vec<f32>], b: &[Vec<f32>]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-5))
}

#[test]
fn sessions_pick_models_by_name_and_a_reload_drops_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let models = tmp.path().join("models");
    for (name, seed) in [("m1", 1), ("m2", 2)] {
        write_checkpoint(&models.join(name), seed);
    }
    let m3 = tmp.path().join("m3");
    write_checkpoint(&m3, 3);
    let proprio = proprio_dim_of(&Some(m3.display().to_string()));

    let domain = unique_domain("repo");
    let repo = ServiceProcess::spawn_serving(SERVICE, "--models", &models, &domain, "repo", &[]);
    // References: each checkpoint served alone.
    let alone = |dir: &Path, name: &str| {
        let _service = ServiceProcess::spawn_with(SERVICE, dir, &domain, name, &[]);
        let mut e = Episode::start(&domain, name, None, proprio);
        e.steps(8)
    };
    let (want1, want2, want3) = (
        alone(&models.join("m1"), "alone1"),
        alone(&models.join("m2"), "alone2"),
        alone(&m3, "alone3"),
    );
    assert!(!same(&want1, &want2) && !same(&want1, &want3));

    // Sessions by name, and the default (the first name).
    let mut a = Episode::start(&domain, "repo", Some("m1"), proprio);
    let mut b = Episode::start(&domain, "repo", Some("m2"), proprio);
    let mut d = Episode::start(&domain, "repo", None, proprio);
    assert!(same(&a.steps(4), &want1[..4]), "m1 by name");
    assert!(same(&b.steps(8), &want2), "m2 by name");
    assert!(same(&d.steps(8), &want1), "the default is m1");

    // An unknown name is refused, naming the models there are.
    let mut bad = connect(&domain, "repo").unwrap();
    bad.start_episode(EpisodeOptions {
        model: ModelName::new("m9"),
        ..Default::default()
    });
    let mut ep = SyntheticEpisode::new(SEED, proprio);
    ep.render(0);
    let views = ep.views();
    match bad.step(&ep.observation(&views, false)) {
        Err(StepError::InvalidInput(m)) => assert!(m.contains("m1, m2"), "{m}"),
        other => panic!("unknown model: {other:?}"),
    }
    let errors_before = a.client.health().unwrap().get(Metric::Errors);

    // m1's folder is replaced by m3's checkpoint, then SIGHUP.
    std::fs::rename(models.join("m1"), tmp.path().join("m1-old")).unwrap();
    std::fs::rename(&m3, models.join("m1")).unwrap();
    repo.signal(libc::SIGHUP);
    // New sessions on m1 get m3 once the reload is installed (within seconds) ...
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let mut probe = Episode::start(&domain, "repo", Some("m1"), proprio);
        let got = probe.steps(8);
        if same(&got, &want3) {
            break;
        }
        assert!(
            same(&got, &want1),
            "a new session on m1 got neither version"
        );
        assert!(Instant::now() < deadline, "the reload never took effect");
        std::thread::sleep(Duration::from_millis(200));
    }
    // ... while the session open since before finishes on the old version, and m2 is as it was.
    assert!(
        same(&a.steps(4), &want1[4..]),
        "the open session kept its model"
    );
    let mut b2 = Episode::start(&domain, "repo", Some("m2"), proprio);
    assert!(same(&b2.steps(8), &want2));
    let health = a.client.health().unwrap();
    assert_eq!(
        health.get(Metric::Errors),
        errors_before,
        "no request failed across the reload"
    );
}
