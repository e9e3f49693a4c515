//! A client process for the end-to-end tests: replays a synthetic episode and prints
//! `step <t> <model_ran> <action values...>` per served step; `--steps 0` runs until killed.

use anyhow::Context;
use samtm_tests::{connect, SyntheticEpisode};

fn arg(args: &[String], name: &str) -> anyhow::Result<String> {
    let i = args
        .iter()
        .position(|a| a == name)
        .with_context(|| format!("missing {name}"))?;
    args.get(i + 1)
        .cloned()
        .with_context(|| format!("{name} needs a value"))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (domain, name) = (arg(&args, "--domain")?, arg(&args, "--name")?);
    let seed: u64 = arg(&args, "--seed")?.parse()?;
    let steps: u64 = arg(&args, "--steps")?.parse()?;
    let mut client = connect(&domain, &name)?;
    client.start_episode(samtm_client::EpisodeOptions {
        seed,
        episode_id: seed,
        ..Default::default()
    });
    let mut episode = SyntheticEpisode::new(
        seed,
        samtm_tests::proprio_dim_of(&arg(&args, "--checkpoint").ok()),
    );
    let mut t = 0u64;
    while steps == 0 || t < steps {
        episode.render(t);
        let views = episode.views();
        let served = client.step(&episode.observation(&views, false))?;
        let values: Vec<String> = served.action.iter().map(|v| format!("{v:.6}")).collect();
        println!("step {t} {} {}", served.model_ran, values.join(" "));
        t += 1;
    }
    Ok(())
}
