//! The KPConv preprocessing pyramid, computed on the CPU per cloud: per level a grid
//! subsampling, capped radius neighbourhoods inside the level and pooling neighbourhoods to
//! the next level; then a stacked batch of several clouds.
//!
//! Level `l` has grid size `dl_l = dl * 2^l` and neighbour radius `r_l = conv_radius * dl_l`.
//! Level 0 is the input, voxelized at `dl` when the config asks for it. Level `l + 1` is the
//! grid subsampling of level `l` at `dl_{l+1}`, and its pooling neighbourhoods are its points'
//! neighbours among level `l` within `r_l`. Neighbours are the nearest first, capped at the
//! level's limit (the reference's GPU ball query takes the first K in index order instead).

use superreg_geometry::neighbors::{KdIndex, Neighbors};
use superreg_geometry::voxel::voxel_subsample;

#[derive(Debug, Clone, PartialEq)]
pub struct PyramidConfig {
    pub first_subsampling_dl: f32,
    /// The automatic grid (`superreg_geometry::scale`): each pair is first put in its own frame
    /// with this many voxels a cloud, in which the grid is `first_subsampling_dl` (1).
    pub auto_points: Option<usize>,
    pub voxelize_input: bool,
    pub num_levels: usize,
    /// Neighbour radius in multiples of the level's grid size.
    pub conv_radius: f32,
    /// Neighbours per point, one limit per level.
    pub neighborhood_limits: Vec<usize>,
}

impl PyramidConfig {
    pub fn grid_size(&self, level: usize) -> f32 {
        superreg_geometry::voxel::level_grid(self.first_subsampling_dl as f64, level) as f32
    }
    pub fn radius(&self, level: usize) -> f32 {
        self.conv_radius * self.grid_size(level)
    }
    pub fn check(&self) -> Result<(), String> {
        superreg_geometry::voxel::check_voxel_size(self.first_subsampling_dl)?;
        if self.num_levels == 0 || self.neighborhood_limits.len() < self.num_levels {
            return Err(format!(
                "{} levels need as many neighbourhood limits, got {}",
                self.num_levels,
                self.neighborhood_limits.len()
            ));
        }
        if !(self.conv_radius.is_finite() && self.conv_radius > 0.0) {
            return Err(format!("conv_radius must be positive, got {}", self.conv_radius));
        }
        Ok(())
    }
}

/// One level of one cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    pub points: Vec<[f32; 3]>,
    /// `[points, limit]` neighbours among this level's points (shadow = `points.len()`).
    pub neighbors: Neighbors,
    /// `[next level points, limit]` neighbours among this level's points; `None` on the last.
    pub pools: Option<Neighbors>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Pyramid {
    pub levels: Vec<Level>,
}

/// Builds the pyramid of one cloud. Non-finite input points are dropped.
pub fn build_pyramid(points: &[[f32; 3]], cfg: &PyramidConfig) -> Result<Pyramid, String> {
    cfg.check()?;
    let mut current: Vec<[f32; 3]> = if cfg.voxelize_input {
        voxel_subsample(points, cfg.first_subsampling_dl)
    } else {
        points
            .iter()
            .copied()
            .filter(superreg_geometry::cloud::is_finite)
            .collect()
    };
    if current.is_empty() {
        return Err("the cloud has no finite points".into());
    }
    let mut levels = Vec::with_capacity(cfg.num_levels);
    for l in 0..cfg.num_levels {
        let index = KdIndex::new(&current);
        let limit = cfg.neighborhood_limits[l];
        let neighbors = index.radius(&current, cfg.radius(l), limit);
        let (pools, next) = if l + 1 < cfg.num_levels {
            let next = voxel_subsample(&current, cfg.grid_size(l + 1));
            (Some(index.radius(&next, cfg.radius(l), limit)), next)
        } else {
            (None, Vec::new())
        };
        levels.push(Level {
            points: std::mem::replace(&mut current, next),
            neighbors,
            pools,
        });
    }
    Ok(Pyramid { levels })
}

impl Pyramid {
    /// Soft overlap labels of the last level (the superpoints) from per-point labels of level 0:
    /// level by level, the mean over each point's valid pooling neighbours (the reference's
    /// `compute_overlaps`). A point without pooling neighbours gets 0.
    pub fn lift_labels(&self, level0: &[f32]) -> Result<Vec<f32>, String> {
        let n0 = self.levels.first().map_or(0, |l| l.points.len());
        if level0.len() != n0 {
            return Err(format!("{} labels for {n0} level-0 points", level0.len()));
        }
        let mut labels = level0.to_vec();
        for level in &self.levels {
            let Some(pools) = &level.pools else { break };
            labels = (0..pools.n_queries)
                .map(|q| {
                    let (sum, count) = pools
                        .row(q)
                        .iter()
                        .filter(|&&i| i != pools.shadow)
                        .fold((0.0f32, 0usize), |(s, c), &i| (s + labels[i as usize], c + 1));
                    if count == 0 {
                        0.0
                    } else {
                        (sum / count as f32).clamp(0.0, 1.0)
                    }
                })
                .collect();
        }
        Ok(labels)
    }
}

/// Several clouds' level stacked: points concatenated, indices offset, the shadow index the
/// total count (one shadow slot shared by all clouds).
#[derive(Debug, Clone, PartialEq)]
pub struct StackedLevel {
    pub points: Vec<[f32; 3]>,
    /// Points of each cloud at this level, in stacking order.
    pub lengths: Vec<usize>,
    pub neighbors: Vec<u32>,
    pub neighbor_limit: usize,
    /// Pooling neighbours of the next level's stacked points into this level's.
    pub pools: Option<Vec<u32>>,
}

impl StackedLevel {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    /// Start offset of each cloud.
    pub fn offsets(&self) -> Vec<usize> {
        let mut o = Vec::with_capacity(self.lengths.len());
        let mut acc = 0;
        for l in &self.lengths {
            o.push(acc);
            acc += l;
        }
        o
    }
}

fn remap(nb: &Neighbors, offset: usize, shadow: u32) -> impl Iterator<Item = u32> + '_ {
    nb.indices
        .iter()
        .map(move |&i| if i == nb.shadow { shadow } else { i + offset as u32 })
}

/// Stacks pyramids in the given order. The batch convention of superreg (as the reference):
/// all sources first, then all targets.
pub fn stack(pyramids: &[&Pyramid]) -> Vec<StackedLevel> {
    let num_levels = pyramids.first().map_or(0, |p| p.levels.len());
    (0..num_levels)
        .map(|l| {
            let lengths: Vec<usize> = pyramids.iter().map(|p| p.levels[l].points.len()).collect();
            let total: usize = lengths.iter().sum();
            let shadow = total as u32;
            let mut points = Vec::with_capacity(total);
            let mut neighbors = Vec::new();
            let mut pools: Option<Vec<u32>> = (l + 1 < num_levels).then(Vec::new);
            let mut offset = 0;
            for p in pyramids {
                let lv = &p.levels[l];
                points.extend_from_slice(&lv.points);
                neighbors.extend(remap(&lv.neighbors, offset, shadow));
                if let (Some(out), Some(pl)) = (pools.as_mut(), &lv.pools) {
                    out.extend(remap(pl, offset, shadow));
                }
                offset += lv.points.len();
            }
            StackedLevel {
                points,
                lengths,
                neighbors,
                neighbor_limit: pyramids[0].levels[l].neighbors.limit,
                pools,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> PyramidConfig {
        PyramidConfig {
            first_subsampling_dl: 0.1,
            auto_points: None,
            voxelize_input: true,
            num_levels: 3,
            conv_radius: 2.5,
            neighborhood_limits: vec![20, 20, 20],
        }
    }

    fn cloud(n: usize) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                let f = i as f32;
                [
                    (f * 0.618).fract() * 2.0,
                    (f * 0.382).fract() * 2.0,
                    (f * 0.123).fract() * 0.5,
                ]
            })
            .collect()
    }

    #[test]
    fn levels_shrink_and_neighbours_respect_radius_and_limit() {
        let c = cfg();
        let p = build_pyramid(&cloud(3000), &c).unwrap();
        assert_eq!(p.levels.len(), 3);
        for (l, lv) in p.levels.iter().enumerate() {
            if l > 0 {
                assert!(lv.points.len() < p.levels[l - 1].points.len());
            }
            let r2 = c.radius(l).powi(2) * (1.0 + 1e-5);
            for q in 0..lv.points.len() {
                let row = lv.neighbors.row(q);
                assert_eq!(row[0] as usize, q, "a point is its own nearest neighbour");
                for &i in row.iter().filter(|&&i| i != lv.neighbors.shadow) {
                    let d2: f32 = (0..3)
                        .map(|k| (lv.points[i as usize][k] - lv.points[q][k]).powi(2))
                        .sum();
                    assert!(d2 <= r2);
                }
            }
            match (&lv.pools, p.levels.get(l + 1)) {
                (Some(pool), Some(next)) => {
                    assert_eq!(pool.n_queries, next.points.len());
                    assert_eq!(pool.shadow as usize, lv.points.len());
                    assert!(
                        pool.counts().iter().all(|&c| c > 0),
                        "every coarse point pools something"
                    );
                }
                (None, None) => {}
                _ => panic!("pools exist exactly between levels"),
            }
        }
        let bad = PyramidConfig {
            neighborhood_limits: vec![20],
            ..c
        };
        assert!(build_pyramid(&cloud(10), &bad).is_err());
        assert!(build_pyramid(&[[f32::NAN; 3]], &cfg()).is_err());
    }

    #[test]
    fn stacking_offsets_indices_and_shares_the_shadow() {
        let c = cfg();
        let a = build_pyramid(&cloud(500), &c).unwrap();
        let b = build_pyramid(&cloud(800)[300..], &c).unwrap();
        let s = stack(&[&a, &b]);
        for (l, sl) in s.iter().enumerate() {
            let (na, nb) = (a.levels[l].points.len(), b.levels[l].points.len());
            assert_eq!(sl.lengths, vec![na, nb]);
            assert_eq!(sl.offsets(), vec![0, na]);
            let shadow = (na + nb) as u32;
            let lim = sl.neighbor_limit;
            for q in 0..nb {
                let orig = b.levels[l].neighbors.row(q);
                let got = &sl.neighbors[(na + q) * lim..(na + q + 1) * lim];
                for (o, g) in orig.iter().zip(got) {
                    let want = if *o == b.levels[l].neighbors.shadow {
                        shadow
                    } else {
                        o + na as u32
                    };
                    assert_eq!(*g, want);
                }
            }
            assert_eq!(sl.pools.is_some(), l + 1 < s.len());
            if let Some(pools) = &sl.pools {
                assert_eq!(pools.len(), s[l + 1].len() * lim);
                assert!(pools.iter().all(|&i| i <= shadow));
            }
        }
    }

    #[test]
    fn lifted_labels_are_means_over_pooling_neighbours() {
        let p = build_pyramid(&cloud(2000), &cfg()).unwrap();
        let n0 = p.levels[0].points.len();
        // Constant labels stay constant; a half-space label lifts to values between 0 and 1
        // that match a direct two-level mean.
        assert!(p.lift_labels(&vec![1.0; n0]).unwrap().iter().all(|&v| v == 1.0));
        let l0: Vec<f32> = p.levels[0].points.iter().map(|q| (q[0] < 1.0) as u8 as f32).collect();
        let got = p.lift_labels(&l0).unwrap();
        let mean = |labels: &[f32], nb: &superreg_geometry::neighbors::Neighbors, q: usize| {
            let v: Vec<f32> = nb
                .row(q)
                .iter()
                .filter(|&&i| i != nb.shadow)
                .map(|&i| labels[i as usize])
                .collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        let pools0 = p.levels[0].pools.as_ref().unwrap();
        let l1: Vec<f32> = (0..pools0.n_queries).map(|q| mean(&l0, pools0, q)).collect();
        let pools1 = p.levels[1].pools.as_ref().unwrap();
        let l2: Vec<f32> = (0..pools1.n_queries).map(|q| mean(&l1, pools1, q)).collect();
        assert_eq!(got.len(), p.levels[2].points.len());
        for (a, b) in got.iter().zip(&l2) {
            assert!((a - b).abs() < 1e-6);
        }
        assert!(got.iter().any(|&v| v > 0.0 && v < 1.0));
        assert!(p.lift_labels(&[1.0]).unwrap_err().contains("labels for"));
    }
}
