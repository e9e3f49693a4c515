//! Frame conversion: u8 RGB (H, W, 3) of any size -> f32 RGB at the network's size.

/// Converts interleaved u8 RGB `sh x sw` to interleaved f32 (0..=255) at `dh x dw`, bilinear
/// (pixel-centre aligned) when the sizes differ.
pub fn rgb_to_f32(src: &[u8], sh: usize, sw: usize, dh: usize, dw: usize, out: &mut Vec<f32>) {
    out.clear();
    if sh == dh && sw == dw {
        out.extend(src.iter().map(|&v| f32::from(v)));
        return;
    }
    out.reserve(dh * dw * 3);
    let sy = sh as f32 / dh as f32;
    let sx = sw as f32 / dw as f32;
    let px = |x: usize, y: usize, c: usize| f32::from(src[(y * sw + x) * 3 + c]);
    for y in 0..dh {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (sh - 1) as f32);
        let y0 = fy.floor() as usize;
        let y1 = (y0 + 1).min(sh - 1);
        let wy = fy - y0 as f32;
        for x in 0..dw {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (sw - 1) as f32);
            let x0 = fx.floor() as usize;
            let x1 = (x0 + 1).min(sw - 1);
            let wx = fx - x0 as f32;
            for c in 0..3 {
                let top = px(x0, y0, c) * (1.0 - wx) + px(x1, y0, c) * wx;
                let bottom = px(x0, y1, c) * (1.0 - wx) + px(x1, y1, c) * wx;
                out.push(top * (1.0 - wy) + bottom * wy);
            }
        }
    }
}

/// Appends an interleaved (H, W, 3) image to `dst` as planar (3, H, W).
pub fn push_chw(hwc: &[f32], h: usize, w: usize, dst: &mut Vec<f32>) {
    let hw = h * w;
    for c in 0..3 {
        dst.extend((0..hw).map(|i| hwc[i * 3 + c]));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_a_plain_conversion() {
        let src: Vec<u8> = (0..2 * 2 * 3).map(|v| v as u8).collect();
        let mut out = Vec::new();
        rgb_to_f32(&src, 2, 2, 2, 2, &mut out);
        assert_eq!(out, src.iter().map(|&v| f32::from(v)).collect::<Vec<_>>());
    }

    #[test]
    fn downscaling_a_constant_image_keeps_it_constant() {
        let src = vec![77u8; 8 * 6 * 3];
        let mut out = Vec::new();
        rgb_to_f32(&src, 8, 6, 4, 3, &mut out);
        assert_eq!(out.len(), 4 * 3 * 3);
        assert!(out.iter().all(|&v| (v - 77.0).abs() < 1e-4));
    }

    #[test]
    fn chw_layout() {
        let hwc = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // 1x2 pixels
        let mut out = Vec::new();
        push_chw(&hwc, 1, 2, &mut out);
        assert_eq!(out, vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
    }
}
