//! Augmentations as composable steps over a pair. The ModelNet protocol of RPMNet (method-notes
//! §3) is the sequence `Crop, RandomRigid, Resample, Jitter, Shuffle`; the 3DMatch and KITTI
//! pipelines reuse the same steps with other values.

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_geometry::transform::Rigid;

use crate::sample::PairSample;

/// A pair being augmented. `*_ids` name each point's index in the clean cloud the pair was cut
/// from (ModelNet), so index-based overlap labels survive resampling and shuffling.
#[derive(Debug, Clone)]
pub struct Working {
    pub src: Vec<[f32; 3]>,
    pub tgt: Vec<[f32; 3]>,
    pub src_ids: Vec<u32>,
    pub tgt_ids: Vec<u32>,
    /// Source into target.
    pub pose: Rigid,
    pub src_overlap: Option<Vec<bool>>,
    pub tgt_overlap: Option<Vec<bool>>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Augment {
    /// Each cloud keeps the points beyond a plane through its centroid normal to a random
    /// direction: the `p_keep` fraction farthest along it, or at `p_keep = 0.5` exactly the
    /// half space `dist > 0` (RPMNet's RandomCrop, so ModelLoNet's pairs are the reference's).
    /// Sets the index-based overlap labels: a point overlaps when its clean index survives the
    /// other cloud's crop.
    Crop { p_keep: f64 },
    /// Moves the source by `Rx Ry Rz` (that order) with each angle uniform in `[0, max_angle_deg]` and a
    /// translation uniform in `[-max_translation, max_translation]^3`.
    RandomRigid { max_angle_deg: f64, max_translation: f64 },
    /// Exactly `count` points per cloud: without replacement when there are enough, else all
    /// points plus random repeats.
    Resample { count: usize },
    /// Gaussian noise of `sigma`, clipped to `±clip`, on every coordinate of both clouds.
    Jitter { sigma: f64, clip: f64 },
    /// Random point order in both clouds.
    Shuffle,
    /// At most `max` points per cloud, a random subset of larger clouds (3DMatch's 30k cap).
    Cap { max: usize },
    /// A small random motion of one cloud (a coin flip: source or target, as the reference)
    /// about its centroid (RegTR's "small" perturbation):
    /// a rotation vector with each component `N(0, rotation_sigma^2)` (radians) and a
    /// translation with each component `N(0, translation_sigma^2)`.
    Perturb {
        rotation_sigma: f64,
        translation_sigma: f64,
    },
    /// A large random motion of one cloud (a coin flip, as the reference; RegTR's "large",
    /// KITTI): Euler `zyx` angles uniform
    /// in `[0, 2 pi)` and a translation uniform in `[-max_translation, max_translation]^3`.
    LargePerturb { max_translation: f64 },
    /// Swaps source and target (inverting the pose) with probability one half.
    Swap,
}

/// The "small" perturbation of RegTR's 3DMatch training (method-notes §3).
pub const SMALL_PERTURB: Augment = Augment::Perturb {
    rotation_sigma: 0.1 * std::f64::consts::PI / 1.732_050_807_568_877_2,
    translation_sigma: 0.1 / 1.732_050_807_568_877_2,
};

fn centroid(points: &[[f32; 3]]) -> [f64; 3] {
    let n = points.len().max(1) as f64;
    std::array::from_fn(|k| points.iter().map(|p| p[k] as f64).sum::<f64>() / n)
}

/// `R` about `c` then `t`: `x -> R (x - c) + c + t`.
fn about(rotation: &Rigid, c: [f64; 3], t: [f64; 3]) -> Rigid {
    let back = Rigid::from_translation([c[0] + t[0], c[1] + t[1], c[2] + t[2]]);
    back.compose(rotation).compose(&Rigid::from_translation(c.map(|v| -v)))
}

fn keep<T: Copy>(v: &[T], idx: &[usize]) -> Vec<T> {
    idx.iter().map(|&i| v[i]).collect()
}

fn crop_indices(points: &[[f32; 3]], p_keep: f64, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let dir = loop {
        let d: [f64; 3] = std::array::from_fn(|_| normal(rng));
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if n > 1e-9 {
            break d.map(|v| v / n);
        }
    };
    half_space(points, dir, p_keep)
}

/// RPMNet's crop rule along unit `dir` through the centroid: at `p_keep = 0.5` the points in
/// front of the plane (`dist > 0`), otherwise those above the `(1 - p_keep)` percentile of the
/// distances (numpy's linear interpolation), in input order; at least one point.
fn half_space(points: &[[f32; 3]], dir: [f64; 3], p_keep: f64) -> Vec<usize> {
    let c = centroid(points);
    let dist: Vec<f64> = points
        .iter()
        .map(|p| (0..3).map(|k| (p[k] as f64 - c[k]) * dir[k]).sum())
        .collect();
    let threshold = if p_keep == 0.5 {
        0.0
    } else {
        let mut sorted = dist.clone();
        sorted.sort_by(f64::total_cmp);
        let at = (1.0 - p_keep) * (sorted.len().max(1) - 1) as f64;
        let (lo, frac) = (at.floor() as usize, at - at.floor());
        let hi = (lo + 1).min(sorted.len() - 1);
        sorted[lo] + frac * (sorted[hi] - sorted[lo])
    };
    let kept: Vec<usize> = (0..points.len()).filter(|&i| dist[i] > threshold).collect();
    if kept.is_empty() {
        // Every point on the plane (a degenerate cloud): keep the farthest one.
        let best = (0..points.len()).max_by(|&a, &b| dist[a].total_cmp(&dist[b]));
        return best.into_iter().collect();
    }
    kept
}

fn resample_indices(n: usize, count: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(rng);
    if count <= n {
        idx.truncate(count);
    } else {
        idx.extend((0..count - n).map(|_| rng.random_range(0..n)));
    }
    idx
}

impl Working {
    /// Both clouds cut from one clean cloud (the ModelNet setting): identity pose.
    pub fn from_clean(points: &[[f32; 3]]) -> Working {
        let ids: Vec<u32> = (0..points.len() as u32).collect();
        Working {
            src: points.to_vec(),
            tgt: points.to_vec(),
            src_ids: ids.clone(),
            tgt_ids: ids,
            pose: Rigid::identity(),
            src_overlap: None,
            tgt_overlap: None,
        }
    }

    /// A pair with its own pose and labels (3DMatch, KITTI).
    pub fn from_sample(s: PairSample) -> Working {
        Working {
            src_ids: (0..s.src.len() as u32).collect(),
            tgt_ids: (0..s.tgt.len() as u32).collect(),
            src: s.src,
            tgt: s.tgt,
            pose: s.pose,
            src_overlap: s.src_overlap,
            tgt_overlap: s.tgt_overlap,
        }
    }

    fn select_src(&mut self, idx: &[usize]) {
        self.src = keep(&self.src, idx);
        self.src_ids = keep(&self.src_ids, idx);
        self.src_overlap = self.src_overlap.as_ref().map(|o| keep(o, idx));
    }

    fn select_tgt(&mut self, idx: &[usize]) {
        self.tgt = keep(&self.tgt, idx);
        self.tgt_ids = keep(&self.tgt_ids, idx);
        self.tgt_overlap = self.tgt_overlap.as_ref().map(|o| keep(o, idx));
    }

    pub fn apply(&mut self, step: &Augment, rng: &mut ChaCha8Rng) {
        match *step {
            Augment::Crop { p_keep } => {
                let s = crop_indices(&self.src, p_keep, rng);
                let t = crop_indices(&self.tgt, p_keep, rng);
                self.select_src(&s);
                self.select_tgt(&t);
                let survives = |ids: &[u32], other: &[u32]| {
                    let set: std::collections::HashSet<u32> = other.iter().copied().collect();
                    ids.iter().map(|i| set.contains(i)).collect::<Vec<bool>>()
                };
                self.src_overlap = Some(survives(&self.src_ids, &self.tgt_ids));
                self.tgt_overlap = Some(survives(&self.tgt_ids, &self.src_ids));
            }
            Augment::RandomRigid {
                max_angle_deg,
                max_translation,
            } => {
                let max = max_angle_deg.to_radians();
                let angles: [f64; 3] = std::array::from_fn(|_| rng.random::<f64>() * max);
                let t: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..=1.0) * max_translation);
                let m = Rigid::from_translation(t).compose(&Rigid::from_rx_ry_rz(angles[0], angles[1], angles[2]));
                for p in &mut self.src {
                    *p = m.apply_f32(p);
                }
                self.pose = self.pose.compose(&m.inverse());
            }
            Augment::Resample { count } => {
                let s = resample_indices(self.src.len(), count, rng);
                let t = resample_indices(self.tgt.len(), count, rng);
                self.select_src(&s);
                self.select_tgt(&t);
            }
            Augment::Jitter { sigma, clip } => {
                for p in self.src.iter_mut().chain(self.tgt.iter_mut()) {
                    for v in p.iter_mut() {
                        *v += (normal(rng) * sigma).clamp(-clip, clip) as f32;
                    }
                }
            }
            Augment::Shuffle => {
                let mut s: Vec<usize> = (0..self.src.len()).collect();
                let mut t: Vec<usize> = (0..self.tgt.len()).collect();
                s.shuffle(rng);
                t.shuffle(rng);
                self.select_src(&s);
                self.select_tgt(&t);
            }
            Augment::Cap { max } => {
                if self.src.len() > max {
                    self.select_src(&resample_indices(self.src.len(), max, rng));
                }
                if self.tgt.len() > max {
                    self.select_tgt(&resample_indices(self.tgt.len(), max, rng));
                }
            }
            Augment::Perturb {
                rotation_sigma,
                translation_sigma,
            } => {
                // The reference moves one cloud, chosen by a coin flip.
                let source = rng.random::<bool>();
                let mut draw = |c: [f64; 3]| {
                    let v: [f64; 3] = std::array::from_fn(|_| normal(rng) * rotation_sigma);
                    let t: [f64; 3] = std::array::from_fn(|_| normal(rng) * translation_sigma);
                    let angle = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    let r = if angle > 0.0 {
                        Rigid::from_axis_angle(v.map(|x| x / angle), angle)
                    } else {
                        Rigid::identity()
                    };
                    about(&r, c, t)
                };
                let m = draw(centroid(if source { &self.src } else { &self.tgt }));
                self.move_one(source, &m);
            }
            Augment::LargePerturb { max_translation } => {
                let source = rng.random::<bool>();
                let mut draw = || {
                    let a: [f64; 3] = std::array::from_fn(|_| rng.random::<f64>() * std::f64::consts::TAU);
                    let t: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..=1.0) * max_translation);
                    let z = Rigid::from_axis_angle([0.0, 0.0, 1.0], a[0]);
                    let y = Rigid::from_axis_angle([0.0, 1.0, 0.0], a[1]);
                    let x = Rigid::from_axis_angle([1.0, 0.0, 0.0], a[2]);
                    Rigid::from_translation(t).compose(&z.compose(&y).compose(&x))
                };
                let m = draw();
                self.move_one(source, &m);
            }
            Augment::Swap => {
                if rng.random::<bool>() {
                    std::mem::swap(&mut self.src, &mut self.tgt);
                    std::mem::swap(&mut self.src_ids, &mut self.tgt_ids);
                    std::mem::swap(&mut self.src_overlap, &mut self.tgt_overlap);
                    self.pose = self.pose.inverse();
                }
            }
        }
    }

    /// Moves the source (`source`) or the target by `m`, keeping the pose consistent.
    fn move_one(&mut self, source: bool, m: &Rigid) {
        let cloud = if source { &mut self.src } else { &mut self.tgt };
        for p in cloud.iter_mut() {
            *p = m.apply_f32(p);
        }
        self.pose = if source {
            self.pose.compose(&m.inverse())
        } else {
            m.compose(&self.pose)
        };
    }

    /// Runs `steps` in order with one random stream seeded by `seed`.
    pub fn run(mut self, steps: &[Augment], seed: u64) -> Working {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for s in steps {
            self.apply(s, &mut rng);
        }
        self
    }

    pub fn into_sample(self, raw: Option<Vec<[f32; 3]>>) -> PairSample {
        PairSample {
            src: self.src,
            tgt: self.tgt,
            pose: self.pose,
            src_overlap: self.src_overlap,
            tgt_overlap: self.tgt_overlap,
            raw,
        }
    }
}

/// The ModelNet (RPMNet "crop") protocol with the given keep ratio.
pub fn modelnet_protocol(p_keep: f64) -> Vec<Augment> {
    vec![
        Augment::Crop { p_keep },
        Augment::RandomRigid {
            max_angle_deg: 45.0,
            max_translation: 0.5,
        },
        Augment::Resample { count: 717 },
        Augment::Jitter {
            sigma: 0.01,
            clip: 0.05,
        },
        Augment::Shuffle,
    ]
}

/// RegTR's 3DMatch training pipeline: small perturbation, jitter N(0, 0.005), shuffle with a
/// cap of 30,000 points, random swap.
pub fn threedmatch_protocol() -> Vec<Augment> {
    vec![
        SMALL_PERTURB,
        Augment::Jitter {
            sigma: 0.005,
            clip: f64::INFINITY,
        },
        Augment::Shuffle,
        Augment::Cap { max: 30_000 },
        Augment::Swap,
    ]
}

/// The KITTI training pipeline: large perturbation, jitter N(0, 0.01), shuffle, swap.
pub fn kitti_protocol() -> Vec<Augment> {
    vec![
        Augment::LargePerturb { max_translation: 4.0 },
        Augment::Jitter {
            sigma: 0.01,
            clip: f64::INFINITY,
        },
        Augment::Shuffle,
        Augment::Swap,
    ]
}

/// A standard normal sample by Box-Muller (no extra crate for one distribution).
pub fn normal<R: Rng>(rng: &mut R) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere(n: usize) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let r = (1.0 - z * z).sqrt();
                let a = i as f32 * 2.399_963;
                [r * a.cos(), r * a.sin(), z]
            })
            .collect()
    }

    #[test]
    fn modelnet_protocol_keeps_the_pose_consistent_and_labels_by_index() {
        let clean = sphere(2048);
        let w = Working::from_clean(&clean).run(&modelnet_protocol(0.7), 3);
        assert_eq!((w.src.len(), w.tgt.len()), (717, 717));
        // Without jitter every point maps exactly onto its clean copy in the target frame.
        for (p, &id) in w.src.iter().zip(&w.src_ids) {
            let q = w.pose.apply_f32(p);
            let c = clean[id as usize];
            let d = (0..3).map(|k| (q[k] - c[k]).powi(2)).sum::<f32>().sqrt();
            assert!(d < 0.05 * 3f32.sqrt() + 1e-4, "{d}");
        }
        let (so, to) = (w.src_overlap.unwrap(), w.tgt_overlap.unwrap());
        // Two 70 % half-space crops of a sphere share roughly 40-70 % of the points.
        let frac = so.iter().filter(|&&b| b).count() as f64 / so.len() as f64;
        assert!(frac > 0.3 && frac <= 1.0, "{frac}");
        assert_eq!(so.len(), 717);
        assert_eq!(to.len(), 717);
        let angle = w.pose.rotation_angle().to_degrees();
        assert!(angle <= 45.0 * 3f64.sqrt() + 1e-9, "{angle}");
        // Same seed, same pair; another seed, another pair.
        let a = Working::from_clean(&clean).run(&modelnet_protocol(0.7), 9);
        let b = Working::from_clean(&clean).run(&modelnet_protocol(0.7), 9);
        assert_eq!(a.src, b.src);
        assert_ne!(a.src, Working::from_clean(&clean).run(&modelnet_protocol(0.7), 10).src);
    }

    /// RPMNet's rule: `dist > 0` at 0.5 (ModelLoNet), numpy's percentile otherwise.
    #[test]
    fn crop_follows_rpmnets_rule() {
        let clean = sphere(1000);
        let dir = [0.48, -0.6, 0.64]; // unit length
        let c = centroid(&clean);
        let dist: Vec<f64> = clean
            .iter()
            .map(|p| (0..3).map(|k| (p[k] as f64 - c[k]) * dir[k]).sum())
            .collect();
        let positive: Vec<usize> = (0..clean.len()).filter(|&i| dist[i] > 0.0).collect();
        assert_eq!(half_space(&clean, dir, 0.5), positive);
        // 0.7: the threshold interpolates sorted[299] and sorted[300] (at 0.3 x 999 = 299.7),
        // so the 700 largest distances stay.
        let kept = half_space(&clean, dir, 0.7);
        assert_eq!(kept.len(), 700);
        let lowest_kept = kept.iter().map(|&i| dist[i]).fold(f64::INFINITY, f64::min);
        let dropped = (0..clean.len()).filter(|i| !kept.contains(i));
        assert!(dropped.map(|i| dist[i]).all(|d| d < lowest_kept));
    }

    /// The ModelNet rotation is `Rx(a) Ry(b) Rz(c)` of the drawn angles, written out here by
    /// hand, and the pose is its inverse.
    #[test]
    fn random_rigid_rotates_by_rx_ry_rz() {
        let clean = sphere(50);
        let (max_angle_deg, max_translation) = (45.0f64, 0.5);
        let mut w = Working::from_clean(&clean);
        w.apply(
            &Augment::RandomRigid {
                max_angle_deg,
                max_translation,
            },
            &mut ChaCha8Rng::seed_from_u64(4),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let a: [f64; 3] = std::array::from_fn(|_| rng.random::<f64>() * max_angle_deg.to_radians());
        let t: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..=1.0) * max_translation);
        let (s, c) = (a.map(f64::sin), a.map(f64::cos));
        let rx = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, c[0], -s[0], 0.0, s[0], c[0]);
        let ry = nalgebra::Matrix3::new(c[1], 0.0, s[1], 0.0, 1.0, 0.0, -s[1], 0.0, c[1]);
        let rz = nalgebra::Matrix3::new(c[2], -s[2], 0.0, s[2], c[2], 0.0, 0.0, 0.0, 1.0);
        let moved = Rigid::new(rx * ry * rz, nalgebra::Vector3::new(t[0], t[1], t[2]));
        let back = w.pose.compose(&moved);
        let off = (back.rotation - nalgebra::Matrix3::identity()).norm();
        assert!(off < 1e-12 && back.translation.norm() < 1e-12, "{back:?}");
    }

    #[test]
    fn crop_keeps_a_half_space_and_labels_match_a_direct_count() {
        let clean = sphere(1000);
        let mut w = Working::from_clean(&clean);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        w.apply(&Augment::Crop { p_keep: 0.5 }, &mut rng);
        assert!((450..=550).contains(&w.src.len()), "{}", w.src.len());
        let tgt: std::collections::HashSet<u32> = w.tgt_ids.iter().copied().collect();
        let expected: Vec<bool> = w.src_ids.iter().map(|i| tgt.contains(i)).collect();
        assert_eq!(w.src_overlap.as_ref().unwrap(), &expected);
        // Jitter is clipped.
        let before = w.src.clone();
        w.apply(&Augment::Jitter { sigma: 1.0, clip: 0.05 }, &mut rng);
        for (a, b) in before.iter().zip(&w.src) {
            assert!((0..3).all(|k| (a[k] - b[k]).abs() <= 0.05 + 1e-6));
        }
        // Resampling above the count repeats points.
        w.apply(&Augment::Resample { count: 800 }, &mut rng);
        assert_eq!(w.src.len(), 800);
        assert_eq!(w.src_overlap.as_ref().unwrap().len(), 800);
    }

    /// Every point of the source lands on its clean twin in the target under the pose.
    fn assert_consistent(w: &Working, tol: f32) {
        let at: std::collections::HashMap<u32, [f32; 3]> =
            w.tgt_ids.iter().copied().zip(w.tgt.iter().copied()).collect();
        for (p, id) in w.src.iter().zip(&w.src_ids) {
            let q = w.pose.apply_f32(p);
            let t = at[id];
            let d = (0..3).map(|k| (q[k] - t[k]).powi(2)).sum::<f32>().sqrt();
            assert!(d < tol, "{d}");
        }
    }

    #[test]
    fn perturbations_swap_and_cap_keep_the_pose_consistent() {
        let clean = sphere(500);
        for seed in 0..8 {
            let steps = [
                SMALL_PERTURB,
                Augment::LargePerturb { max_translation: 4.0 },
                Augment::Swap,
            ];
            let w = Working::from_clean(&clean).run(&steps, seed);
            assert_consistent(&w, 1e-4);
            assert!(w.pose.rotation_angle() > 1e-3);
        }
        // Swaps happen about half of the time and invert the pose.
        let swapped = (0..200)
            .filter(|&s| {
                let mut w = Working::from_clean(&clean);
                w.src_ids[0] = 9999;
                w.run(&[Augment::Swap], s).tgt_ids[0] == 9999
            })
            .count();
        assert!((70..130).contains(&swapped), "{swapped}");
        let w = Working::from_clean(&clean).run(&[Augment::Shuffle, Augment::Cap { max: 300 }], 1);
        assert_eq!((w.src.len(), w.tgt.len()), (300, 300));
        let w = Working::from_clean(&clean).run(&threedmatch_protocol(), 5);
        assert_eq!(w.src.len(), 500);
        // The small perturbation moves each cloud about its own centroid: the centroid moves by
        // the translation only (sigma 0.058 per axis), not by the rotation.
        let w = Working::from_clean(
            &sphere(500)
                .iter()
                .map(|p| [p[0] + 10.0, p[1], p[2]])
                .collect::<Vec<_>>(),
        )
        .run(&[SMALL_PERTURB], 3);
        let c = centroid(&w.src);
        assert!((c[0] - 10.0).abs() < 0.4 && c[1].abs() < 0.4, "{c:?}");
        // Each perturbation moves exactly one cloud, the source about half of the time.
        for step in [SMALL_PERTURB, Augment::LargePerturb { max_translation: 4.0 }] {
            let moved_source = (0..100)
                .filter(|&s| {
                    let w = Working::from_clean(&clean).run(&[step], s);
                    let (src_moved, tgt_moved) = (w.src != clean, w.tgt != clean);
                    assert!(src_moved != tgt_moved, "seed {s}: exactly one cloud moves");
                    assert_consistent(&w, 1e-4);
                    src_moved
                })
                .count();
            assert!((30..70).contains(&moved_source), "{moved_source} of 100");
        }
    }
}
