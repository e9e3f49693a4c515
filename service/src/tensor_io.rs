//! Where shared memory meets tensors: RGB8 views (any size, in shared memory) are resized
//! bilinearly, straight from the request, into a reusable (3, S, S) f32 buffer in 0..255.

/// Resizes an RGB8 `width x height` image into `out` as channel-major (3, side, side) f32.
/// `out` must hold `3 * side * side` values; returns false if sizes do not fit.
pub fn resize_rgb_chw(
    rgb: &[u8],
    width: usize,
    height: usize,
    side: usize,
    out: &mut [f32],
) -> bool {
    if rgb.len() != width * height * 3 || out.len() != 3 * side * side || width == 0 || height == 0
    {
        return false;
    }
    let plane = side * side;
    // Pixel-centre aligned sampling (as OpenCV's INTER_LINEAR / PIL's bilinear without
    // antialiasing).
    let sx = width as f32 / side as f32;
    let sy = height as f32 / side as f32;
    for oy in 0..side {
        let fy = ((oy as f32 + 0.5) * sy - 0.5).max(0.0);
        let y0 = (fy as usize).min(height - 1);
        let y1 = (y0 + 1).min(height - 1);
        let wy = fy - y0 as f32;
        for ox in 0..side {
            let fx = ((ox as f32 + 0.5) * sx - 0.5).max(0.0);
            let x0 = (fx as usize).min(width - 1);
            let x1 = (x0 + 1).min(width - 1);
            let wx = fx - x0 as f32;
            let at = |x: usize, y: usize, c: usize| rgb[(y * width + x) * 3 + c] as f32;
            for c in 0..3 {
                let top = at(x0, y0, c) * (1.0 - wx) + at(x1, y0, c) * wx;
                let bottom = at(x0, y1, c) * (1.0 - wx) + at(x1, y1, c) * wx;
                out[c * plane + oy * side + ox] = top * (1.0 - wy) + bottom * wy;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_a_layout_change_only() {
        let rgb: Vec<u8> = (0..2 * 2 * 3).map(|v| v as u8 * 10).collect();
        let mut out = vec![0.0; 12];
        assert!(resize_rgb_chw(&rgb, 2, 2, 2, &mut out));
        // channel 0 of the 4 pixels, then channel 1, ...
        assert_eq!(&out[..4], &[0.0, 30.0, 60.0, 90.0]);
        assert_eq!(&out[4..8], &[10.0, 40.0, 70.0, 100.0]);
    }

    #[test]
    fn downscale_averages_and_bad_sizes_are_refused() {
        let rgb = [0u8, 0, 0, 200, 200, 200]; // 2x1: black, grey
        let mut out = vec![0.0; 3];
        assert!(resize_rgb_chw(&rgb, 2, 1, 1, &mut out));
        assert!((out[0] - 100.0).abs() < 1e-4);
        assert!(!resize_rgb_chw(&rgb, 3, 1, 1, &mut out));
    }
}
