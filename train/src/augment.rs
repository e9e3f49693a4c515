//! Image augmentation, as in ATM: with probability `p` one colour jitter for the whole sample
//! (every view and frame of it), then a random shift per view with replicate padding.
//!
//! Images are interleaved RGB, row-major, `f32` in 0..=255. A shift moves the image content by
//! `(dx, dy)` pixels (right, down); points on it move by `(dx / W, dy / H)` in normalised
//! coordinates, so track labels stay on the pixels they label.

use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Augmentation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AugmentConfig {
    /// Probability that a sample is augmented at all.
    pub probability: f64,
    /// Jitter strength for brightness, contrast and saturation (factor in 1 +- s).
    pub colour: f32,
    /// Hue shift range (fraction of the hue circle, +- h).
    pub hue: f32,
    /// Smallest shift in pixels (inclusive).
    pub shift_min: i32,
    /// Largest shift in pixels (inclusive).
    pub shift_max: i32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            probability: 0.9,
            colour: 0.3,
            hue: 0.3,
            shift_min: -3,
            shift_max: 4,
        }
    }
}

impl AugmentConfig {
    /// No augmentation.
    pub fn off() -> Self {
        Self {
            probability: 0.0,
            ..Self::default()
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum JitterOp {
    Brightness,
    Contrast,
    Saturation,
    Hue,
}

/// One colour jitter, drawn once per sample (torchvision order: the four ops in random order).
#[derive(Debug, Clone, PartialEq)]
pub struct ColourJitter {
    brightness: f32,
    contrast: f32,
    saturation: f32,
    hue: f32,
    order: [JitterOp; 4],
}

impl ColourJitter {
    pub fn sample(rng: &mut impl Rng, cfg: &AugmentConfig) -> Self {
        let mut factor = |s: f32| {
            if s > 0.0 {
                rng.random_range((1.0 - s).max(0.0)..=1.0 + s)
            } else {
                1.0
            }
        };
        let brightness = factor(cfg.colour);
        let contrast = factor(cfg.colour);
        let saturation = factor(cfg.colour);
        let hue = if cfg.hue > 0.0 {
            rng.random_range(-cfg.hue..=cfg.hue)
        } else {
            0.0
        };
        let mut order = [
            JitterOp::Brightness,
            JitterOp::Contrast,
            JitterOp::Saturation,
            JitterOp::Hue,
        ];
        order.shuffle(rng);
        Self {
            brightness,
            contrast,
            saturation,
            hue,
            order,
        }
    }

    /// Applies the jitter in place to one interleaved RGB image.
    pub fn apply(&self, rgb: &mut [f32]) {
        for op in self.order {
            match op {
                JitterOp::Brightness => blend_constant(rgb, self.brightness, 0.0),
                JitterOp::Contrast => {
                    let mean = mean_gray(rgb);
                    blend_constant(rgb, self.contrast, mean);
                }
                JitterOp::Saturation => blend_gray(rgb, self.saturation),
                JitterOp::Hue => shift_hue(rgb, self.hue),
            }
        }
    }
}

fn gray(r: f32, g: f32, b: f32) -> f32 {
    0.299 * r + 0.587 * g + 0.114 * b
}

fn mean_gray(rgb: &[f32]) -> f32 {
    let n = rgb.len() / 3;
    if n == 0 {
        return 0.0;
    }
    let sum: f64 = rgb
        .chunks_exact(3)
        .map(|p| f64::from(gray(p[0], p[1], p[2])))
        .sum();
    (sum / n as f64) as f32
}

/// `out = f * x + (1 - f) * other`, clamped to 0..=255.
fn blend_constant(rgb: &mut [f32], factor: f32, other: f32) {
    for v in rgb.iter_mut() {
        *v = (factor * *v + (1.0 - factor) * other).clamp(0.0, 255.0);
    }
}

fn blend_gray(rgb: &mut [f32], factor: f32) {
    for p in rgb.chunks_exact_mut(3) {
        let g = gray(p[0], p[1], p[2]);
        for v in p.iter_mut() {
            *v = (factor * *v + (1.0 - factor) * g).clamp(0.0, 255.0);
        }
    }
}

fn shift_hue(rgb: &mut [f32], shift: f32) {
    if shift == 0.0 {
        return;
    }
    for p in rgb.chunks_exact_mut(3) {
        let (h, s, v) = rgb_to_hsv(p[0] / 255.0, p[1] / 255.0, p[2] / 255.0);
        let (r, g, b) = hsv_to_rgb((h + shift).rem_euclid(1.0), s, v);
        p[0] = (r * 255.0).clamp(0.0, 255.0);
        p[1] = (g * 255.0).clamp(0.0, 255.0);
        p[2] = (b * 255.0).clamp(0.0, 255.0);
    }
}

/// RGB in 0..=1 to (hue in 0..1, saturation, value).
fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let delta = max - min;
    let s = if max > 0.0 { delta / max } else { 0.0 };
    if delta <= f32::EPSILON {
        return (0.0, s, max);
    }
    let h = if max == r {
        ((g - b) / delta).rem_euclid(6.0)
    } else if max == g {
        (b - r) / delta + 2.0
    } else {
        (r - g) / delta + 4.0
    };
    (h / 6.0, s, max)
}

fn hsv_to_rgb(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let h6 = h * 6.0;
    let sector = h6.floor();
    let f = h6 - sector;
    let p = v * (1.0 - s);
    let q = v * (1.0 - s * f);
    let t = v * (1.0 - s * (1.0 - f));
    match (sector as i32).rem_euclid(6) {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

/// A shift of one view, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Shift {
    pub dx: i32,
    pub dy: i32,
}

impl Shift {
    pub fn sample(rng: &mut impl Rng, cfg: &AugmentConfig) -> Self {
        Self {
            dx: rng.random_range(cfg.shift_min..=cfg.shift_max),
            dy: rng.random_range(cfg.shift_min..=cfg.shift_max),
        }
    }

    pub fn is_zero(&self) -> bool {
        self.dx == 0 && self.dy == 0
    }

    /// Moves the content of an interleaved RGB image (`h x w`) by the shift; pixels that come
    /// in from outside copy the nearest border pixel (replicate padding).
    pub fn apply(&self, rgb: &[f32], h: usize, w: usize, out: &mut Vec<f32>) {
        out.clear();
        out.reserve(h * w * 3);
        let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
        for y in 0..h {
            let sy = clamp(y as i64 - i64::from(self.dy), h);
            for x in 0..w {
                let sx = clamp(x as i64 - i64::from(self.dx), w);
                let i = (sy * w + sx) * 3;
                out.extend_from_slice(&rgb[i..i + 3]);
            }
        }
    }

    /// Moves normalised points `(x / W, y / H)` (interleaved x, y) with the image content.
    pub fn apply_points(&self, xy: &mut [f32], h: usize, w: usize) {
        let (ox, oy) = (self.dx as f32 / w as f32, self.dy as f32 / h as f32);
        for p in xy.chunks_exact_mut(2) {
            p[0] += ox;
            p[1] += oy;
        }
    }
}

/// The augmentation drawn for one sample: maybe a jitter, and one shift per view.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleAugment {
    pub jitter: Option<ColourJitter>,
    pub shifts: Vec<Shift>,
}

impl SampleAugment {
    /// Draws the augmentation of a sample with `views` views.
    pub fn sample(rng: &mut impl Rng, cfg: &AugmentConfig, views: usize) -> Self {
        if cfg.probability <= 0.0 || !rng.random_bool(cfg.probability.min(1.0)) {
            return Self::none(views);
        }
        let jitter = Some(ColourJitter::sample(rng, cfg));
        let shifts = (0..views).map(|_| Shift::sample(rng, cfg)).collect();
        Self { jitter, shifts }
    }

    pub fn none(views: usize) -> Self {
        Self {
            jitter: None,
            shifts: vec![Shift::default(); views],
        }
    }

    /// Augments one image of view `view` in place (jitter, then shift).
    pub fn apply_image(&self, view: usize, rgb: &mut Vec<f32>, h: usize, w: usize) {
        if let Some(j) = &self.jitter {
            j.apply(rgb);
        }
        if let Some(s) = self.shifts.get(view).filter(|s| !s.is_zero()) {
            let mut out = Vec::new();
            s.apply(rgb, h, w, &mut out);
            *rgb = out;
        }
    }

    /// Shifts normalised points of view `view`.
    pub fn apply_points(&self, view: usize, xy: &mut [f32], h: usize, w: usize) {
        if let Some(s) = self.shifts.get(view) {
            s.apply_points(xy, h, w);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn image(h: usize, w: usize) -> Vec<f32> {
        (0..h * w * 3).map(|i| (i * 7 % 251) as f32).collect()
    }

    #[test]
    fn shift_moves_a_marked_pixel_and_its_point_together() {
        let (h, w) = (16, 20);
        let mut img = vec![0f32; h * w * 3];
        let (px, py) = (5usize, 9usize);
        img[(py * w + px) * 3] = 255.0;
        let s = Shift { dx: 3, dy: -2 };
        let mut out = Vec::new();
        s.apply(&img, h, w, &mut out);
        let (nx, ny) = (px + 3, py - 2);
        assert_eq!(out[(ny * w + nx) * 3], 255.0);
        assert_eq!(out.iter().filter(|v| **v > 0.0).count(), 1);
        // the point at the pixel centre moves onto the new pixel centre
        let mut xy = [(px as f32 + 0.5) / w as f32, (py as f32 + 0.5) / h as f32];
        s.apply_points(&mut xy, h, w);
        assert!((xy[0] * w as f32 - (nx as f32 + 0.5)).abs() < 1e-4);
        assert!((xy[1] * h as f32 - (ny as f32 + 0.5)).abs() < 1e-4);
    }

    #[test]
    fn shift_replicates_the_border() {
        let (h, w) = (4, 4);
        let img = image(h, w);
        let mut out = Vec::new();
        Shift { dx: 2, dy: 0 }.apply(&img, h, w, &mut out);
        // columns 0..=2 of each row all copy source column 0
        for y in 0..h {
            for x in 0..=2 {
                assert_eq!(out[(y * w + x) * 3], img[(y * w) * 3]);
            }
        }
    }

    #[test]
    fn shifts_stay_in_range() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let cfg = AugmentConfig::default();
        let mut seen = std::collections::HashSet::new();
        for _ in 0..2000 {
            let s = Shift::sample(&mut rng, &cfg);
            assert!((-3..=4).contains(&s.dx) && (-3..=4).contains(&s.dy));
            seen.insert(s.dx);
        }
        assert_eq!(seen.len(), 8);
    }

    #[test]
    fn hsv_round_trip() {
        for &(r, g, b) in &[
            (0.2f32, 0.5, 0.9),
            (1.0, 0.0, 0.0),
            (0.3, 0.3, 0.3),
            (0.9, 0.8, 0.1),
        ] {
            let (h, s, v) = rgb_to_hsv(r, g, b);
            let (r2, g2, b2) = hsv_to_rgb(h, s, v);
            assert!((r - r2).abs() < 1e-5 && (g - g2).abs() < 1e-5 && (b - b2).abs() < 1e-5);
        }
    }

    #[test]
    fn jitter_keeps_values_in_range_and_changes_the_image() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let cfg = AugmentConfig::default();
        let orig = image(8, 8);
        let mut changed = 0;
        for _ in 0..10 {
            let mut img = orig.clone();
            ColourJitter::sample(&mut rng, &cfg).apply(&mut img);
            assert!(img.iter().all(|v| (0.0..=255.0).contains(v)));
            if img != orig {
                changed += 1;
            }
        }
        assert_eq!(changed, 10);
    }

    #[test]
    fn off_never_augments() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..100 {
            let a = SampleAugment::sample(&mut rng, &AugmentConfig::off(), 2);
            assert_eq!(a, SampleAugment::none(2));
        }
    }
}
