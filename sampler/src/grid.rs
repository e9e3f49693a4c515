//! ATM's "double grid" of query points.
//!
//! Grid A is `linspace(0.05, 0.85, g)` squared, grid B is `linspace(0.15, 0.95, g)` squared
//! (B = A shifted by 0.1 on both axes), each enumerated with x as the slow index; A's `g^2`
//! points come first, then B's. For `n` points, `g` is the smallest side with `2 g^2 >= n` and
//! the first `n` points of that sequence are used (n = 32 gives ATM's 4x4 + 4x4 exactly).

/// Side of each of the two grids for `n` points: smallest `g` with `2 g^2 >= n`.
fn side_for(n: usize) -> usize {
    let mut g = 1;
    while 2 * g * g < n {
        g += 1;
    }
    g
}

/// numpy's `linspace(start, stop, num)[i]` (num = 1 gives `start`).
fn linspace_at(start: f64, stop: f64, num: usize, i: usize) -> f64 {
    if num <= 1 {
        return start;
    }
    start + (stop - start) * (i as f64) / ((num - 1) as f64)
}

/// The `i`-th point of the double-grid sequence with side `g`.
fn grid_point(g: usize, i: usize) -> [f32; 2] {
    let per_grid = g * g;
    let (start, stop) = if i < per_grid {
        (0.05, 0.85)
    } else {
        (0.15, 0.95)
    };
    let j = i % per_grid;
    let (xi, yi) = (j / g, j % g);
    [
        linspace_at(start, stop, g, xi) as f32,
        linspace_at(start, stop, g, yi) as f32,
    ]
}

/// Writes `out.len() / 2` double-grid points as interleaved `(x, y)` pairs.
pub fn write_double_grid(out: &mut [f32]) {
    let n = out.len() / 2;
    let g = side_for(n);
    for (i, pair) in out.chunks_exact_mut(2).enumerate() {
        let [x, y] = grid_point(g, i);
        pair[0] = x;
        pair[1] = y;
    }
}

/// The first `n` double-grid points.
pub fn double_grid(n: usize) -> Vec<[f32; 2]> {
    let g = side_for(n);
    (0..n).map(|i| grid_point(g, i)).collect()
}

/// Writes grid points `first..first + out.len() / 2` of the `total`-point grid (used to fill
/// the slots of an empty class with the grid points of those slots).
pub(crate) fn write_grid_range(out: &mut [f32], total: usize, first: usize) {
    let g = side_for(total);
    for (k, pair) in out.chunks_exact_mut(2).enumerate() {
        let [x, y] = grid_point(g, first + k);
        pair[0] = x;
        pair[1] = y;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atm_grid_matches_reference() {
        let pts = double_grid(32);
        let a = [0.05f32, 0.05 + 0.8 / 3.0, 0.05 + 1.6 / 3.0, 0.85];
        let b = [0.15f32, 0.15 + 0.8 / 3.0, 0.15 + 1.6 / 3.0, 0.95];
        for (i, p) in pts.iter().enumerate() {
            let axis = if i < 16 { &a } else { &b };
            let j = i % 16;
            assert!((p[0] - axis[j / 4]).abs() < 1e-6, "x of {i}: {p:?}");
            assert!((p[1] - axis[j % 4]).abs() < 1e-6, "y of {i}: {p:?}");
        }
        // x is the slow index: the first four points share x = 0.05.
        assert!(pts[..4].iter().all(|p| (p[0] - 0.05).abs() < 1e-6));
        assert!((pts[1][1] - a[1]).abs() < 1e-6);
    }

    #[test]
    fn other_counts_are_prefixes_inside_the_image() {
        for n in [1usize, 2, 5, 8, 17, 50, 64] {
            let pts = double_grid(n);
            assert_eq!(pts.len(), n);
            assert!(pts
                .iter()
                .all(|p| (0.0..1.0).contains(&p[0]) && (0.0..1.0).contains(&p[1])));
        }
        assert_eq!(double_grid(8).len(), 8);
        // 8 points: g = 2, A = {0.05, 0.85}^2 then B = {0.15, 0.95}^2.
        assert_eq!(double_grid(8)[4], [0.15, 0.15]);
    }

    #[test]
    fn flat_writer_matches() {
        let mut flat = vec![0.0f32; 64];
        write_double_grid(&mut flat);
        let pts = double_grid(32);
        for (i, p) in pts.iter().enumerate() {
            assert_eq!([flat[2 * i], flat[2 * i + 1]], *p);
        }
    }
}
