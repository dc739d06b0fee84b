//! The normal equations of one Levenberg-Marquardt step of the pose graph,
//! `(H + lambda (diag H + 1e-9)) x = -g`, six unknowns a scan. Dense while the system is small
//! (Cholesky: exact, and quick up to a few hundred scans); past that block-sparse, one 6 x 6
//! block a scan and one an edge, solved by conjugate gradients preconditioned by the inverse
//! of the diagonal blocks, each pass linear in the edges where the dense factorisation is cubic
//! in the scans.

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

/// Unknowns up to which the equations are dense by default: a map of 41 scans, past `map`'s
/// all-pairs size, where every pair is an edge and the blocks fill the matrix anyway. On a ring
/// of scans each joined to its next three the two take the same time at 25 scans and the
/// blocks win past it (50: 0.54 against 0.67 s, 200: 3.0 against 11.1 s; BENCHMARKS.md).
pub const DENSE_UP_TO: usize = 240;

/// Relative residual at which conjugate gradients stop.
const TOLERANCE: f64 = 1e-10;

/// `H` and `g` of the weighted least squares, dense or by blocks.
pub enum Normal {
    Dense {
        h: DMatrix<f64>,
        g: DVector<f64>,
    },
    Sparse {
        /// A block a scan.
        diag: Vec<Matrix6<f64>>,
        /// A block a pair of scans joined by an edge, `(a, b)` with `a < b` (`H_ab`; `H_ba` is
        /// its transpose).
        off: BTreeMap<(usize, usize), Matrix6<f64>>,
        g: DVector<f64>,
    },
}

impl Normal {
    /// Zero equations of `count` unknowns (a multiple of six), dense or sparse.
    pub fn new(count: usize, dense: bool) -> Normal {
        if dense {
            Normal::Dense {
                h: DMatrix::zeros(count, count),
                g: DVector::zeros(count),
            }
        } else {
            Normal::Sparse {
                diag: vec![Matrix6::zeros(); count / 6],
                off: BTreeMap::new(),
                g: DVector::zeros(count),
            }
        }
    }

    /// Adds one edge's terms, `s J^T J` and `s J^T r`: `jac` lists its Jacobian's columns, each
    /// an unknown and the derivative of the six residuals by it.
    pub fn add(&mut self, s: f64, r: &[f64; 6], jac: &[(usize, [f64; 6])]) {
        let dot = |x: &[f64; 6], y: &[f64; 6]| (0..6).map(|m| x[m] * y[m]).sum::<f64>();
        match self {
            Normal::Dense { h, g } => {
                for (a, ja) in jac {
                    g[*a] += s * dot(ja, r);
                    for (b, jb) in jac {
                        h[(*a, *b)] += s * dot(ja, jb);
                    }
                }
            }
            Normal::Sparse { diag, off, g } => {
                for (a, ja) in jac {
                    g[*a] += s * dot(ja, r);
                    for (b, jb) in jac {
                        let (na, nb) = (a / 6, b / 6);
                        let v = s * dot(ja, jb);
                        if na == nb {
                            diag[na][(a % 6, b % 6)] += v;
                        } else if na < nb {
                            // The (b, a) entry is the same block's transpose: counted once.
                            off.entry((na, nb)).or_insert_with(Matrix6::zeros)[(a % 6, b % 6)] += v;
                        }
                    }
                }
            }
        }
    }

    /// The step of the damped equations; `None` when they are not positive definite (or,
    /// sparse, when conjugate gradients do not converge), so that the caller damps more.
    pub fn step(&self, lambda: f64) -> Option<DVector<f64>> {
        match self {
            Normal::Dense { h, g } => {
                let mut damped = h.clone();
                for i in 0..h.nrows() {
                    damped[(i, i)] += lambda * (h[(i, i)] + 1e-9);
                }
                Some(damped.cholesky()?.solve(&(-g)))
            }
            Normal::Sparse { diag, off, g } => {
                let damped: Vec<Matrix6<f64>> = diag
                    .iter()
                    .map(|d| {
                        let mut m = *d;
                        for k in 0..6 {
                            m[(k, k)] += lambda * (d[(k, k)] + 1e-9);
                        }
                        m
                    })
                    .collect();
                conjugate_gradients(&damped, off, &(-g))
            }
        }
    }
}

/// `y = A x` for the block matrix of diagonal blocks `diag` and upper blocks `off`.
fn multiply(diag: &[Matrix6<f64>], off: &BTreeMap<(usize, usize), Matrix6<f64>>, x: &DVector<f64>) -> DVector<f64> {
    let block = |v: &DVector<f64>, i: usize| Vector6::from_iterator(v.rows(6 * i, 6).iter().copied());
    let mut y = DVector::zeros(x.len());
    for (i, d) in diag.iter().enumerate() {
        let v = d * block(x, i);
        y.rows_mut(6 * i, 6).copy_from(&v);
    }
    for (&(a, b), m) in off {
        let ya = m * block(x, b);
        let yb = m.transpose() * block(x, a);
        let (sa, sb) = (y.rows(6 * a, 6) + ya, y.rows(6 * b, 6) + yb);
        y.rows_mut(6 * a, 6).copy_from(&sa);
        y.rows_mut(6 * b, 6).copy_from(&sb);
    }
    y
}

/// Solves `A x = b` (`A` symmetric positive definite, by blocks) by conjugate gradients with
/// the inverse diagonal blocks as preconditioner.
fn conjugate_gradients(
    diag: &[Matrix6<f64>],
    off: &BTreeMap<(usize, usize), Matrix6<f64>>,
    b: &DVector<f64>,
) -> Option<DVector<f64>> {
    let inverse: Vec<Matrix6<f64>> = diag.iter().map(|d| d.try_inverse()).collect::<Option<_>>()?;
    let precondition = |r: &DVector<f64>| {
        let mut z = DVector::zeros(r.len());
        for (i, p) in inverse.iter().enumerate() {
            let v = p * Vector6::from_iterator(r.rows(6 * i, 6).iter().copied());
            z.rows_mut(6 * i, 6).copy_from(&v);
        }
        z
    };
    let scale = b.norm();
    let mut x = DVector::zeros(b.len());
    if scale == 0.0 {
        return Some(x);
    }
    let mut r = b.clone();
    let mut z = precondition(&r);
    let mut p = z.clone();
    let mut rz = r.dot(&z);
    for _ in 0..(10 * b.len()).max(100) {
        let q = multiply(diag, off, &p);
        let pq = p.dot(&q);
        if !(pq > 0.0 && pq.is_finite()) {
            return None;
        }
        let alpha = rz / pq;
        x.axpy(alpha, &p, 1.0);
        r.axpy(-alpha, &q, 1.0);
        if r.norm() <= TOLERANCE * scale {
            return Some(x);
        }
        z = precondition(&r);
        let next = r.dot(&z);
        p = &z + (next / rz) * &p;
        rz = next;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same equations, dense and by blocks, give the same step: a chain of four scans with
    /// an edge between the first and the last, each edge's Jacobian a fixed pattern.
    #[test]
    fn blocks_and_dense_give_the_same_step() {
        let count = 24;
        let (mut dense, mut sparse) = (Normal::new(count, true), Normal::new(count, false));
        for (k, (a, b)) in [(0, 1), (1, 2), (2, 3), (0, 3)].into_iter().enumerate() {
            let jac: Vec<(usize, [f64; 6])> = (0..6)
                .flat_map(|c| {
                    let f = |node: usize, sign: f64| {
                        let col: [f64; 6] = std::array::from_fn(|m| {
                            sign * (1.0 + ((m + c + k) % 5) as f64 * 0.3 + (m == c) as u8 as f64 * 2.0)
                        });
                        (6 * node + c, col)
                    };
                    [f(a, 1.0), f(b, -1.0)]
                })
                .collect();
            let r: [f64; 6] = std::array::from_fn(|m| (m as f64 - 2.5) * 0.1 * (k + 1) as f64);
            dense.add(0.5 + k as f64, &r, &jac);
            sparse.add(0.5 + k as f64, &r, &jac);
        }
        for lambda in [1e-4, 1.0] {
            let (x, y) = (dense.step(lambda).unwrap(), sparse.step(lambda).unwrap());
            let d = (&x - &y).amax();
            assert!(d < 1e-8 * x.amax().max(1.0), "lambda {lambda}: {d}");
        }
    }
}
