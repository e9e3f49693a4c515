//! `samtm-dataset-check FILE...`: validates episode files and prints a summary of each.
//!
//! `--require-on-mask NAME=FRACTION` (repeatable) also fails unless, in every view, at least
//! FRACTION of the visible tracked points of class NAME land on pixels of that class (the
//! collector's reprojection check).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use samtm_dataset::{Episode, ViewData};

#[derive(Parser, Debug)]
#[command(about = "Validate samtm episode files and print a summary")]
struct Args {
    /// Episode files (.safetensors).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// NAME=FRACTION: minimum share of visible points of class NAME on their class's pixels.
    #[arg(long = "require-on-mask", value_name = "NAME=FRACTION")]
    require_on_mask: Vec<String>,
    /// Only external views count for --require-on-mask (wrist views see fingers up close).
    #[arg(long)]
    external_only: bool,
}

fn parse_requirement(s: &str) -> Result<(String, f64)> {
    let (name, frac) = s
        .rsplit_once('=')
        .with_context(|| format!("--require-on-mask {s:?}: expected NAME=FRACTION"))?;
    let frac: f64 = frac
        .parse()
        .with_context(|| format!("--require-on-mask {s:?}: bad fraction"))?;
    Ok((name.to_owned(), frac))
}

/// (visible points of `label`, of which on a pixel of `label`) over all steps.
fn on_mask(view: &ViewData<'_>, label: u8) -> (u64, u64) {
    let (w, h) = (view.width(), view.height());
    let (mut visible, mut on) = (0u64, 0u64);
    for t in 0..view.num_steps() {
        let (Some(pts), Some(vis), Some(seg)) = (view.points(t), view.visible(t), view.seg(t))
        else {
            continue;
        };
        for (i, (&c, &v)) in view.classes().iter().zip(vis).enumerate() {
            if c != label || v == 0 {
                continue;
            }
            visible += 1;
            let (x, y) = (pts[2 * i], pts[2 * i + 1]);
            if (0.0..1.0).contains(&x) && (0.0..1.0).contains(&y) {
                let (col, row) = ((x * w as f32) as usize, (y * h as f32) as usize);
                if seg.get(row * w + col) == Some(&label) {
                    on += 1;
                }
            }
        }
    }
    (visible, on)
}

fn main() -> Result<()> {
    let args = Args::parse();
    let reqs: Vec<(String, f64)> = args
        .require_on_mask
        .iter()
        .map(|s| parse_requirement(s))
        .collect::<Result<_>>()?;
    let mut failures = 0usize;
    for file in &args.files {
        let ep = Episode::open(file)?;
        let m = ep.meta();
        println!(
            "{}: task {} seed {} steps {} success {} source {} proprio {} actions {}",
            file.display(),
            m.task,
            m.seed,
            m.num_steps,
            m.success,
            m.source,
            ep.proprio_dim(),
            ep.action_dim().map_or("none".to_owned(), |a| format!(
                "{a} ({})",
                m.action_space
                    .as_ref()
                    .map_or("", |s| s.control_mode.as_str())
            )),
        );
        for view in ep.views() {
            let vm = view.meta();
            println!(
                "  view {} ({:?}) {}x{}: {} tracked points",
                vm.name,
                vm.role,
                vm.width,
                vm.height,
                view.num_points()
            );
            for class in &m.classes {
                let n = view.classes().iter().filter(|&&c| c == class.label).count();
                let (visible, on) = on_mask(&view, class.label);
                let share = if visible > 0 {
                    on as f64 / visible as f64
                } else {
                    0.0
                };
                let pixels = view
                    .seg(0)
                    .map_or(0, |s| s.iter().filter(|&&l| l == class.label).count());
                println!(
                    "    class {} {:?}: {n} points, visible {:.2}, on own mask {:.3}, pixels at t=0 {pixels}",
                    class.label,
                    class.name,
                    visible as f64 / (n.max(1) * view.num_steps()) as f64,
                    share
                );
                for (name, min) in &reqs {
                    if (name == &class.name || name == &class.prompt)
                        && !(args.external_only && vm.role != samtm_dataset::ViewRole::External)
                        && (visible == 0 || share < *min)
                    {
                        eprintln!(
                            "FAIL {}: view {}: {:.3} of visible {name:?} points on their mask < {min}",
                            file.display(),
                            vm.name,
                            share
                        );
                        failures += 1;
                    }
                }
            }
        }
        for (name, _) in &reqs {
            if m.label_of(name).is_none() {
                bail!("{}: no class named {name:?}", file.display());
            }
        }
    }
    if failures > 0 {
        bail!("{failures} on-mask requirement(s) failed");
    }
    Ok(())
}
