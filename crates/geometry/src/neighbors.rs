//! Kd-tree neighbourhoods in the dense layout KPConv consumes: `[n_queries, limit]` index rows,
//! nearest first, empty slots filled with a shadow index equal to the number of supports.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::cloud::is_finite;

/// Dense neighbour rows. `indices[q * limit + k]` is the k-th nearest support of query `q`
/// or `shadow` when there are fewer than `k + 1` within reach.
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbors {
    pub indices: Vec<u32>,
    pub n_queries: usize,
    pub limit: usize,
    pub shadow: u32,
}

impl Neighbors {
    pub fn row(&self, q: usize) -> &[u32] {
        &self.indices[q * self.limit..(q + 1) * self.limit]
    }
    /// Number of real (non-shadow) neighbours of each query.
    pub fn counts(&self) -> Vec<usize> {
        (0..self.n_queries)
            .map(|q| self.row(q).iter().filter(|&&i| i != self.shadow).count())
            .collect()
    }
}

/// A kd-tree over support points. Non-finite supports are left out of the tree, so they are
/// never returned as neighbours.
pub struct KdIndex {
    /// `None` when no support is finite.
    tree: Option<ImmutableKdTree<f32, 3>>,
    /// Tree item -> support index, when some supports were left out.
    remap: Option<Vec<u32>>,
    n_supports: usize,
}

impl KdIndex {
    pub fn new(supports: &[[f32; 3]]) -> Self {
        let finite = supports.iter().all(is_finite);
        let (pts, remap) = if finite {
            (None, None)
        } else {
            let keep: Vec<u32> = (0..supports.len() as u32)
                .filter(|&i| is_finite(&supports[i as usize]))
                .collect();
            let pts: Vec<[f32; 3]> = keep.iter().map(|&i| supports[i as usize]).collect();
            (Some(pts), Some(keep))
        };
        let slice = pts.as_deref().unwrap_or(supports);
        let tree = if slice.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(slice).ok()
        };
        Self {
            tree,
            remap,
            n_supports: supports.len(),
        }
    }

    pub fn n_supports(&self) -> usize {
        self.n_supports
    }

    fn support(&self, item: u32) -> u32 {
        self.remap.as_ref().map_or(item, |r| r[item as usize])
    }

    /// Up to `limit` nearest supports within `radius` of `q` (inclusive), nearest first, with
    /// squared distances.
    pub fn radius_one(&self, q: &[f32; 3], radius: f32, limit: usize) -> Vec<(u32, f32)> {
        let Some(k) = NonZeroUsize::new(limit) else {
            return Vec::new();
        };
        let Some(tree) = self.tree.as_ref().filter(|_| is_finite(q)) else {
            return Vec::new();
        };
        tree.query(q)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .within(radius * radius)
            .execute()
            .into_iter()
            .map(|r| (self.support(r.item), r.distance))
            .collect()
    }

    /// The `k` nearest supports of `q` (fewer if the tree is smaller), nearest first.
    pub fn knn_one(&self, q: &[f32; 3], k: usize) -> Vec<(u32, f32)> {
        self.radius_one(q, f32::INFINITY, k)
    }

    /// The nearest support and its squared distance, if any.
    pub fn nearest_one(&self, q: &[f32; 3]) -> Option<(u32, f32)> {
        let tree = self.tree.as_ref().filter(|_| is_finite(q))?;
        let r = tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
        Some((self.support(r.item), r.distance))
    }

    /// Capped radius search for many queries, in parallel, in the dense KPConv layout.
    pub fn radius(&self, queries: &[[f32; 3]], radius: f32, limit: usize) -> Neighbors {
        self.dense(queries, limit, |q| self.radius_one(q, radius, limit))
    }

    /// k-nearest neighbours for many queries, in the dense layout.
    pub fn knn(&self, queries: &[[f32; 3]], k: usize) -> Neighbors {
        self.dense(queries, k, |q| self.knn_one(q, k))
    }

    /// Nearest support of every query with its squared distance (`None` for no support).
    pub fn nearest(&self, queries: &[[f32; 3]]) -> Vec<Option<(u32, f32)>> {
        queries.par_iter().map(|q| self.nearest_one(q)).collect()
    }

    fn dense<F>(&self, queries: &[[f32; 3]], limit: usize, f: F) -> Neighbors
    where
        F: Fn(&[f32; 3]) -> Vec<(u32, f32)> + Sync,
    {
        let shadow = self.n_supports as u32;
        let mut indices = vec![shadow; queries.len() * limit];
        if limit > 0 {
            indices
                .par_chunks_mut(limit)
                .zip(queries.par_iter())
                .for_each(|(row, q)| {
                    for (slot, (i, _)) in row.iter_mut().zip(f(q)) {
                        *slot = i;
                    }
                });
        }
        Neighbors {
            indices,
            n_queries: queries.len(),
            limit,
            shadow,
        }
    }
}

/// Median distance from each point to its nearest other point, over at most `max_samples`
/// evenly strided points: the spacing that `inspect` reports.
pub fn median_spacing(points: &[[f32; 3]], max_samples: usize) -> Option<f64> {
    let index = KdIndex::new(points);
    let stride = (points.len() / max_samples.max(1)).max(1);
    let mut d: Vec<f64> = points
        .par_iter()
        .step_by(stride)
        .filter_map(|q| {
            let hits = index.knn_one(q, 2);
            // The first hit is the point itself (distance 0) unless duplicates exist.
            hits.get(1).map(|&(_, d2)| (d2 as f64).sqrt())
        })
        .collect();
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    d.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Some(d[mid])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(sup: &[[f32; 3]], q: &[f32; 3], r: f32, limit: usize) -> Vec<u32> {
        let mut v: Vec<(f32, u32)> = sup
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let d: f32 = (0..3).map(|k| (s[k] - q[k]).powi(2)).sum();
                (d, i as u32)
            })
            .filter(|(d, _)| *d <= r * r)
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        v.into_iter().take(limit).map(|(_, i)| i).collect()
    }

    fn cloud(n: usize, seed: u32) -> Vec<[f32; 3]> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s as f32 / u32::MAX as f32) * 2.0 - 1.0
        };
        (0..n).map(|_| [next(), next(), next()]).collect()
    }

    #[test]
    fn radius_matches_brute_force_nearest_first() {
        let sup = cloud(800, 1);
        let qs = cloud(50, 2);
        let index = KdIndex::new(&sup);
        let nb = index.radius(&qs, 0.3, 12);
        assert_eq!(nb.shadow, 800);
        for (qi, q) in qs.iter().enumerate() {
            let want = brute(&sup, q, 0.3, 12);
            let got: Vec<u32> = nb.row(qi).iter().copied().filter(|&i| i != 800).collect();
            assert_eq!(got.len(), want.len());
            // Same set; order by distance (ties may permute).
            let mut g = got.clone();
            let mut w = want.clone();
            g.sort();
            w.sort();
            assert_eq!(g, w, "query {qi}");
            let dist = |i: u32| -> f32 { (0..3).map(|k| (sup[i as usize][k] - q[k]).powi(2)).sum() };
            assert!(got.windows(2).all(|p| dist(p[0]) <= dist(p[1])));
        }
    }

    #[test]
    fn knn_and_shadow_slots() {
        let sup = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [f32::NAN, 0.0, 0.0], [3.0, 0.0, 0.0]];
        let index = KdIndex::new(&sup);
        let nb = index.knn(&[[0.9, 0.0, 0.0]], 5);
        assert_eq!(nb.row(0), &[1, 0, 3, 4, 4]);
        assert_eq!(nb.counts(), vec![3]);
        let empty = KdIndex::new(&[]);
        assert_eq!(empty.radius(&[[0.0; 3]], 1.0, 3).row(0), &[0, 0, 0]);
        assert!(empty.nearest_one(&[0.0; 3]).is_none());
    }

    #[test]
    fn spacing_of_a_grid() {
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                pts.push([i as f32 * 0.05, j as f32 * 0.05, 0.0]);
            }
        }
        let s = median_spacing(&pts, 10_000).unwrap();
        assert!((s - 0.05).abs() < 1e-6);
    }
}
