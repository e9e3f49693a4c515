//! 3x3, stride 1, padding 1 convolutions by Winograd's F(2x2, 3x3) (Lavin & Gray, 2016): each
//! 2x2 output tile from a 4x4 input tile in 16 multiplications per channel pair instead of 36,
//! as 16 GEMMs (O x C) * (C x tiles). These convolutions are most of ResNet-18's arithmetic,
//! so the backbone does 2.25x fewer multiply-adds in them; the transforms are additions only,
//! and the result matches the direct convolution to f32 rounding (tested against candle's).

use rayon::prelude::*;

use super::conv::gemm_strided;

/// The transformed weights of one convolution and its shape.
#[derive(Debug, Clone)]
pub(crate) struct Winograd {
    /// U[xi] = G g G^T for xi = 0..16, each (out, in) row-major: 16 * out * in values.
    u: Vec<f32>,
    out_c: usize,
    in_c: usize,
}

/// G g G^T for one 3x3 kernel `g` (row-major), as 16 values.
fn kernel_transform(g: &[f32]) -> [f32; 16] {
    // G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]].
    let gmul = |v: [f32; 3]| -> [f32; 4] {
        [
            v[0],
            0.5 * (v[0] + v[1] + v[2]),
            0.5 * (v[0] - v[1] + v[2]),
            v[2],
        ]
    };
    let cols: Vec<[f32; 4]> = (0..3).map(|j| gmul([g[j], g[3 + j], g[6 + j]])).collect();
    let mut out = [0f32; 16];
    for r in 0..4 {
        let row = gmul([cols[0][r], cols[1][r], cols[2][r]]);
        out[r * 4..r * 4 + 4].copy_from_slice(&row);
    }
    out
}

/// B^T d B for one 4x4 tile `d` (row-major).
fn input_transform(d: &[f32; 16]) -> [f32; 16] {
    // B^T = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]].
    let bt = |a: f32, b: f32, c: f32, e: f32| [a - c, b + c, c - b, b - e];
    let mut t = [0f32; 16];
    for j in 0..4 {
        let col = bt(d[j], d[4 + j], d[8 + j], d[12 + j]);
        for r in 0..4 {
            t[r * 4 + j] = col[r];
        }
    }
    let mut out = [0f32; 16];
    for r in 0..4 {
        let row = bt(t[r * 4], t[r * 4 + 1], t[r * 4 + 2], t[r * 4 + 3]);
        out[r * 4..r * 4 + 4].copy_from_slice(&row);
    }
    out
}

/// A^T m A for one 4x4 tile `m`: the 2x2 outputs, row-major.
fn output_transform(m: &[f32; 16]) -> [f32; 4] {
    // A^T = [[1, 1, 1, 0], [0, 1, -1, -1]].
    let at = |a: f32, b: f32, c: f32, e: f32| [a + b + c, b - c - e];
    let mut t = [[0f32; 2]; 4];
    for (j, tj) in t.iter_mut().enumerate() {
        *tj = at(m[j], m[4 + j], m[8 + j], m[12 + j]);
    }
    let r0 = at(t[0][0], t[1][0], t[2][0], t[3][0]);
    let r1 = at(t[0][1], t[1][1], t[2][1], t[3][1]);
    [r0[0], r0[1], r1[0], r1[1]]
}

impl Winograd {
    /// From a (out, in, 3, 3) row-major weight.
    pub(crate) fn new(weight: &[f32], out_c: usize, in_c: usize) -> Self {
        let mut u = vec![0f32; 16 * out_c * in_c];
        for o in 0..out_c {
            for c in 0..in_c {
                let g = &weight[(o * in_c + c) * 9..(o * in_c + c + 1) * 9];
                for (xi, v) in kernel_transform(g).into_iter().enumerate() {
                    u[(xi * out_c + o) * in_c + c] = v;
                }
            }
        }
        Self { u, out_c, in_c }
    }

    /// The convolution (no bias) of one image `x` (in, h, w) into `dst` (out, h, w);
    /// `v` and `m` are scratch buffers reused between calls.
    pub(crate) fn forward_image(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        dst: &mut [f32],
        v: &mut Vec<f32>,
        m: &mut Vec<f32>,
    ) {
        let (o_n, c_n) = (self.out_c, self.in_c);
        let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
        let tiles = th * tw;
        // V laid out [c][xi][tile] (each channel's block written by one task), M [o][xi][tile].
        v.resize(c_n * 16 * tiles, 0.0);
        m.resize(o_n * 16 * tiles, 0.0);
        v.par_chunks_mut(16 * tiles)
            .enumerate()
            .for_each(|(c, vc)| {
                let plane = &x[c * h * w..(c + 1) * h * w];
                for ti in 0..th {
                    for tj in 0..tw {
                        let mut d = [0f32; 16];
                        for r in 0..4 {
                            let y = (2 * ti + r) as isize - 1;
                            if y < 0 || y as usize >= h {
                                continue;
                            }
                            let line = &plane[y as usize * w..(y as usize + 1) * w];
                            for s in 0..4 {
                                let xx = (2 * tj + s) as isize - 1;
                                if xx >= 0 && (xx as usize) < w {
                                    d[r * 4 + s] = line[xx as usize];
                                }
                            }
                        }
                        let t = ti * tw + tj;
                        for (xi, val) in input_transform(&d).into_iter().enumerate() {
                            vc[xi * tiles + t] = val;
                        }
                    }
                }
            });
        for xi in 0..16 {
            gemm_strided(
                &mut m[xi * tiles..],
                16 * tiles,
                &self.u[xi * o_n * c_n..(xi + 1) * o_n * c_n],
                c_n,
                &v[xi * tiles..],
                16 * tiles,
                (o_n, c_n, tiles),
            );
        }
        dst.par_chunks_mut(h * w)
            .enumerate()
            .for_each(|(o, plane)| {
                let mo = &m[o * 16 * tiles..(o + 1) * 16 * tiles];
                for ti in 0..th {
                    for tj in 0..tw {
                        let t = ti * tw + tj;
                        let mut tile = [0f32; 16];
                        for (xi, val) in tile.iter_mut().enumerate() {
                            *val = mo[xi * tiles + t];
                        }
                        let y = output_transform(&tile);
                        for a in 0..2 {
                            let row = 2 * ti + a;
                            if row >= h {
                                continue;
                            }
                            for b in 0..2 {
                                let col = 2 * tj + b;
                                if col < w {
                                    plane[row * w + col] = y[a * 2 + b];
                                }
                            }
                        }
                    }
                }
            });
    }
}
