//! Loss curves as a PNG (plotters, bitmap backend).
//!
//! Text uses DejaVu Sans Mono compiled into the binary (`train/fonts/`, Bitstream Vera / DejaVu
//! licence, see `fonts/LICENSE_DEJAVU`), so plotting works on a machine without system fonts.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::error::TrainError;
use crate::history::History;

static FONT: &[u8] = include_bytes!("../fonts/DejaVuSansMono.ttf");
const FAMILY: &str = "sans-serif";

fn register_font() -> Result<(), TrainError> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE
        .get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err(TrainError::Plot(
            "the embedded font could not be parsed".into(),
        ))
    }
}

fn plot_err(e: impl std::fmt::Display) -> TrainError {
    TrainError::Plot(e.to_string())
}

const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Draws training (total and parts) and validation losses against the step, log-scale y, and
/// writes the PNG atomically to `path`.
pub fn plot_losses(history: &History, title: &str, path: &Path) -> Result<(), TrainError> {
    register_font()?;
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    series.push((
        "train".into(),
        history
            .train
            .iter()
            .map(|p| (p.step as f64, p.loss))
            .collect(),
    ));
    let part_names: Vec<String> = history
        .train
        .first()
        .map(|p| p.parts.iter().map(|(n, _)| n.clone()).collect())
        .unwrap_or_default();
    if part_names.len() > 1 {
        for (i, name) in part_names.iter().enumerate() {
            series.push((
                format!("train {name}"),
                history
                    .train
                    .iter()
                    .filter_map(|p| p.parts.get(i).map(|v| (p.step as f64, v.1)))
                    .collect(),
            ));
        }
    }
    series.push((
        "validation".into(),
        history
            .val
            .iter()
            .map(|p| (p.step as f64, p.loss))
            .collect(),
    ));

    let positive = |v: f64| v.is_finite() && v > 0.0;
    let ys: Vec<f64> = series
        .iter()
        .flat_map(|(_, s)| s.iter().map(|p| p.1))
        .filter(|v| positive(*v))
        .collect();
    let xs: Vec<f64> = series
        .iter()
        .flat_map(|(_, s)| s.iter().map(|p| p.0))
        .collect();
    let (y_min, y_max) = ys.iter().fold((f64::INFINITY, 0f64), |(lo, hi), v| {
        (lo.min(*v), hi.max(*v))
    });
    let (y_min, y_max) = if ys.is_empty() {
        (1e-3, 1.0)
    } else {
        (y_min * 0.8, y_max * 1.25)
    };
    let x_max = xs.iter().cloned().fold(1.0, f64::max);

    let tmp = crate::atomic::tmp_path(path).with_extension("png");
    {
        let root = BitMapBackend::new(&tmp, (900, 560)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FAMILY, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(0f64..x_max, (y_min..y_max).log_scale())
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .label_style((FAMILY, 13))
            .light_line_style(RGBColor(246, 246, 246))
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(plot_err)?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            let pts: Vec<(f64, f64)> = pts.iter().copied().filter(|p| positive(p.1)).collect();
            if pts.is_empty() {
                continue;
            }
            let width = if i == 0 || name == "validation" { 2 } else { 1 };
            let style = colour.stroke_width(width);
            let drawn = chart
                .draw_series(LineSeries::new(pts.clone(), style))
                .map_err(plot_err)?;
            drawn
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], style));
            if name == "validation" {
                chart
                    .draw_series(pts.iter().map(|p| Circle::new(*p, 3, colour.filled())))
                    .map_err(plot_err)?;
            }
        }
        chart
            .configure_series_labels()
            .label_font((FAMILY, 13))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    std::fs::rename(&tmp, path).map_err(|source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::history::{TrainPoint, ValPoint};

    #[test]
    fn writes_a_png_with_drawn_pixels() {
        let mut h = History::default();
        for s in 0..50u64 {
            let l = 1.0 / (1.0 + s as f64);
            h.train.push(TrainPoint {
                step: s * 10,
                loss: l,
                parts: vec![("track".into(), l * 0.7), ("recon".into(), l * 0.3)],
                lr: 1e-3,
                samples_per_s: 10.0,
            });
        }
        h.val.push(ValPoint {
            step: 250,
            loss: 0.01,
            parts: vec![],
        });
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("loss.png");
        plot_losses(&h, "planner", &p).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (900, 560));
        let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(non_white > 5000, "{non_white}");
        // nothing but the PNG left in the directory
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
