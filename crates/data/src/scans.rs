//! The user's own scans: a folder of point clouds with no poses and no pair list. Each training
//! pair is two partial views of one scan, so its ground truth is known by construction.
//!
//! A view is a slab of the scan cut by a plane: along a random direction the source keeps the
//! points below one percentile and the target those above another, so the two views share the
//! slab between the percentiles, and the overlap ratio (shared points over the smaller view) is
//! set exactly by the two percentiles. Plane cuts are what a sensor's field of view does at a
//! scan's edge, they work on any scan (a single depth frame, a lidar sweep, an object), and they
//! cost one sort; the percentiles are taken on the scan thinned to a grid, so the ratio is one of
//! surface, not of raw points (a depth frame is denser near the sensor). Then each view is
//! thinned at random (density changes), jittered (sensor noise), and moved by its own rigid
//! motion (any rotation for objects, mostly yaw about the up axis for upright scans); the
//! loader voxelizes each view on its own grid, so the two views never share a sample.
//!
//! Scale comes from the data ([`superreg_geometry::scale`]): each scan's grid is measured once
//! when it is read, and the noise is expressed in that grid.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_geometry::Rigid;
use superreg_geometry::io::{self, Format};
use superreg_geometry::scale::auto_voxel;
use superreg_geometry::transform::reduce_to_cube;
use superreg_geometry::voxel::voxel_subsample;

use crate::augment::normal;
use crate::sample::{PairDataset, PairSample, mix_seed};

/// A scan needs at least this many points (on its fine grid) to be cut into two views.
pub const MIN_SCAN_POINTS: usize = 64;
/// Points sampled on the surface of a mesh file (`.off`): the count every reader of a mesh uses.
pub const MESH_POINTS: usize = io::off::MESH_SAMPLES;
/// A scan is kept on a grid this many times finer than its automatic grid: fine enough that
/// every view's own grid (finer than the scan's, as a view is smaller) still averages several
/// points, coarse enough that a 300k-point scan costs ~20k points per view.
const FINE_GRID: f64 = 3.0;

/// One scan of the folder, on its fine grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    pub path: PathBuf,
    pub points: Vec<[f32; 3]>,
    /// Points in the file (finite ones).
    pub raw_points: usize,
    /// The scan's automatic grid (input units): what its noise is measured in.
    pub grid: f64,
}

/// What a folder read gave: the usable scans, and what was skipped and why.
#[derive(Debug, Clone, Default)]
pub struct Folder {
    pub scans: Vec<Scan>,
    /// One line per skipped cloud file, naming it.
    pub skipped: Vec<String>,
    /// Files whose extension is not a cloud format (not read).
    pub ignored: usize,
    /// Folders and files reached a second time through a link, left out.
    pub repeats: usize,
}

/// Every file under `dir`, recursively, sorted, hidden ones left out, each folder and each file
/// once however many links reach it: a link back up the tree would otherwise be walked forever,
/// and two links to one scan would make it two scans (one of them perhaps the validation copy
/// of a training scan). Returns how many repeated entries were left out, for a note.
pub fn files_under(dir: &Path, out: &mut Vec<PathBuf>) -> Result<usize, String> {
    let mut seen = std::collections::HashSet::new();
    let mut repeats = 0;
    walk(dir, out, &mut seen, &mut repeats)?;
    Ok(repeats)
}

fn walk(
    dir: &Path,
    out: &mut Vec<PathBuf>,
    seen: &mut std::collections::HashSet<PathBuf>,
    repeats: &mut usize,
) -> Result<(), String> {
    let real = std::fs::canonicalize(dir).map_err(|e| format!("{}: cannot list the folder: {e}", dir.display()))?;
    if !seen.insert(real) {
        *repeats += 1;
        return Ok(());
    }
    let entries = std::fs::read_dir(dir).map_err(|e| format!("{}: cannot list the folder: {e}", dir.display()))?;
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    for p in paths {
        let hidden = p
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with('.'));
        if hidden {
            continue;
        }
        if p.is_dir() {
            walk(&p, out, seen, repeats)?;
        } else if seen.insert(std::fs::canonicalize(&p).unwrap_or_else(|_| p.clone())) {
            // A dangling link keeps its own name: its reader then says it cannot be read.
            out.push(p);
        } else {
            *repeats += 1;
        }
    }
    Ok(())
}

/// Reads one scan: a point cloud file, or a mesh sampled on its surface.
fn read_scan(path: &Path, format: Format, target: usize, seed: u64) -> Result<Scan, String> {
    let points = match format {
        Format::Off => {
            let bytes = io::read_bytes(path).map_err(|e| e.to_string())?;
            // As `read_cloud` reads a mesh, but with this scan's own seed.
            let mesh = io::off::parse(&bytes).map_err(|e| e.in_file(path).to_string())?;
            io::off::to_cloud(&mesh, seed)
                .map_err(|e| e.in_file(path).to_string())?
                .points
        }
        _ => {
            io::read_cloud(path, Some(format))
                .map_err(|e| e.to_string())?
                .finite_only()
                .points
        }
    };
    let raw_points = points.len();
    let grid = auto_voxel(&points, target)
        .ok_or_else(|| format!("{}: fewer than two distinct finite points", path.display()))?;
    let fine = voxel_subsample(&points, (grid / FINE_GRID) as f32);
    let points = if fine.len() < points.len() { fine } else { points };
    if points.len() < MIN_SCAN_POINTS {
        return Err(format!(
            "{}: {} points, too few to cut into two views (at least {MIN_SCAN_POINTS})",
            path.display(),
            points.len()
        ));
    }
    Ok(Scan {
        path: path.to_path_buf(),
        points,
        raw_points,
        grid,
    })
}

/// Every cloud file under `root` (recursively, in path order, hidden entries left out), read in
/// parallel. A file that cannot be read or is too small is skipped and named in
/// [`Folder::skipped`]; the caller warns. `target` is the automatic grid's point count.
pub fn read_folder(root: &Path, target: usize, seed: u64) -> Result<Folder, String> {
    if !root.is_dir() {
        return Err(format!("{}: not a folder", root.display()));
    }
    let mut files = Vec::new();
    let repeats = files_under(root, &mut files)?;
    let clouds: Vec<(usize, PathBuf, Format)> = files
        .iter()
        .filter_map(|p| Format::from_path(p).map(|f| (p.clone(), f)))
        .enumerate()
        .map(|(i, (p, f))| (i, p, f))
        .collect();
    let ignored = files.len() - clouds.len();
    use rayon::prelude::*;
    let read: Vec<Result<Scan, String>> = clouds
        .par_iter()
        .map(|(i, p, f)| read_scan(p, *f, target, mix_seed(&[seed, 0x5CA2, *i as u64])))
        .collect();
    let mut folder = Folder {
        ignored,
        repeats,
        ..Folder::default()
    };
    for r in read {
        match r {
            Ok(s) => folder.scans.push(s),
            Err(e) => folder.skipped.push(e),
        }
    }
    if folder.scans.is_empty() {
        let names: Vec<&str> = Format::ALL.iter().map(|f| f.name()).collect();
        return Err(format!(
            "{}: no usable scan ({} cloud files, {} skipped, {ignored} other files; formats: {}){}",
            root.display(),
            clouds.len(),
            folder.skipped.len(),
            names.join(", "),
            folder
                .skipped
                .first()
                .map_or(String::new(), |s| format!("; first: {s}"))
        ));
    }
    Ok(folder)
}

/// How views are rotated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rotation {
    /// Any orientation (objects, unknown orientation); the views apart by at most the cube's
    /// cell, as `register` tries the source in the cube's 24 rotations.
    Any,
    /// Uniform yaw about `up`, plus a tilt of `tilt_deg` (standard deviation) about a random
    /// horizontal axis (upright scans: rooms, streets).
    Yaw { up: [f64; 3], tilt_deg: f64 },
}

/// The up axis of a folder of scans, if every scan is clearly upright about the same coordinate
/// axis: its extent along that axis (between the 2nd and 98th percentiles, so a few stray points
/// do not count) is under half its extent along each of the other two. Lidar sweeps, street and
/// building scans are so; a depth frame, an object or a room corner is not, and gets any rotation.
pub fn upright_axis(scans: &[Scan]) -> Option<usize> {
    let axis_of = |scan: &Scan| -> Option<usize> {
        let extent: Vec<f64> = (0..3)
            .map(|k| {
                let mut v: Vec<f64> = scan.points.iter().map(|p| p[k] as f64).collect();
                v.sort_by(f64::total_cmp);
                quantile(&v, 0.98) - quantile(&v, 0.02)
            })
            .collect();
        let up = (0..3).min_by(|&a, &b| extent[a].total_cmp(&extent[b]))?;
        (0..3)
            .filter(|&k| k != up)
            .all(|k| extent[up] < 0.5 * extent[k])
            .then_some(up)
    };
    let first = axis_of(scans.first()?)?;
    scans[1..].iter().all(|s| axis_of(s) == Some(first)).then_some(first)
}

/// How two views are made from a scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewConfig {
    /// Range of the overlap ratio: shared points over the smaller view.
    pub overlap: [f64; 2],
    pub rotation: Rotation,
    /// Standard deviation of the per-point noise, in the scan's grid cells.
    pub noise: f64,
    /// Range of the fraction of points each view keeps (density changes).
    pub density: [f64; 2],
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|x| x / n)
}

fn random_direction(rng: &mut ChaCha8Rng) -> [f64; 3] {
    loop {
        let d: [f64; 3] = std::array::from_fn(|_| normal(rng));
        if (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() > 1e-6 {
            return unit(d);
        }
    }
}

/// `d` with its component along unit `up` removed, normalised (`None` if `d` is along `up`).
fn horizontal(d: [f64; 3], up: [f64; 3]) -> Option<[f64; 3]> {
    let along = (0..3).map(|k| d[k] * up[k]).sum::<f64>();
    let h: [f64; 3] = std::array::from_fn(|k| d[k] - along * up[k]);
    ((h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt() > 1e-6).then(|| unit(h))
}

fn horizontal_direction(up: [f64; 3], rng: &mut ChaCha8Rng) -> [f64; 3] {
    loop {
        if let Some(h) = horizontal(random_direction(rng), up) {
            return h;
        }
    }
}

impl Rotation {
    fn uniform(rng: &mut ChaCha8Rng) -> Matrix3<f64> {
        // A normalised 4-d Gaussian is a uniform unit quaternion.
        let q: [f64; 4] = std::array::from_fn(|_| normal(rng));
        let q = UnitQuaternion::new_normalize(Quaternion::new(q[0], q[1], q[2], q[3]));
        *q.to_rotation_matrix().matrix()
    }

    /// The rotations of the two views. `Any`: the pair turned as a whole by a uniform rotation,
    /// the views apart by a uniform rotation reduced to the cube's cell (at most 62.8 degrees),
    /// which is what is left once `register` has tried the source in the cube's 24 rotations.
    /// `Yaw`: each view by its own yaw and tilt.
    fn draw_pair(&self, rng: &mut ChaCha8Rng) -> (Matrix3<f64>, Matrix3<f64>) {
        match *self {
            Rotation::Any => {
                let whole = Self::uniform(rng);
                let apart = reduce_to_cube(&Self::uniform(rng));
                (whole, apart * whole)
            }
            Rotation::Yaw { up, tilt_deg } => {
                let mut one = || {
                    let yaw = Rigid::from_axis_angle(up, rng.random::<f64>() * std::f64::consts::TAU);
                    let tilt =
                        Rigid::from_axis_angle(horizontal_direction(up, rng), normal(rng) * tilt_deg.to_radians());
                    tilt.compose(&yaw).rotation
                };
                (one(), one())
            }
        }
    }

    /// The direction of a cut: horizontal for upright scans (a field of view ends sideways).
    fn cut_direction(&self, rng: &mut ChaCha8Rng) -> [f64; 3] {
        match *self {
            Rotation::Any => random_direction(rng),
            Rotation::Yaw { up, .. } => horizontal_direction(up, rng),
        }
    }
}

/// The value below which a fraction `q` of the sorted values lie.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let at = (q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[at]
}

/// Two views of `scan` with the pose mapping the source view into the target view.
pub fn make_views(scan: &Scan, cfg: &ViewConfig, seed: u64) -> PairSample {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dir = cfg.rotation.cut_direction(&mut rng);
    // Overlap ratio rho of the smaller view b: a keeps the lowest p_a, b the highest p_b, they
    // share p_a + p_b - 1 = rho p_b, and b is the smaller: p_b <= 1 / (2 - rho).
    let rho = rng.random_range(cfg.overlap[0]..=cfg.overlap[1]);
    let p_b = rng.random_range(0.75..=1.0) / (2.0 - rho);
    let p_a = 1.0 - p_b * (1.0 - rho);
    let proj: Vec<f64> = scan
        .points
        .iter()
        .map(|p| (0..3).map(|k| p[k] as f64 * dir[k]).sum())
        .collect();
    let mut sorted = proj.clone();
    sorted.sort_by(f64::total_cmp);
    let (below, above) = (quantile(&sorted, p_a), quantile(&sorted, 1.0 - p_b));
    let mut a: Vec<[f32; 3]> = Vec::new();
    let mut b: Vec<[f32; 3]> = Vec::new();
    for (p, &t) in scan.points.iter().zip(&proj) {
        if t <= below {
            a.push(*p);
        }
        if t >= above {
            b.push(*p);
        }
    }
    let sigma = cfg.noise * scan.grid;
    let (ra, rb) = cfg.rotation.draw_pair(&mut rng);
    let view = |pts: Vec<[f32; 3]>, rotation: Matrix3<f64>, rng: &mut ChaCha8Rng| -> (Vec<[f32; 3]>, Rigid) {
        let keep = rng.random_range(cfg.density[0]..=cfg.density[1]);
        let kept: Vec<[f32; 3]> = pts.into_iter().filter(|_| rng.random::<f64>() < keep).collect();
        let shift = Vector3::from_fn(|_, _| normal(rng) * 10.0 * scan.grid);
        let motion = Rigid::new(rotation, shift);
        let moved = kept
            .iter()
            .map(|p| {
                let noisy: [f32; 3] = std::array::from_fn(|k| p[k] + (normal(rng) * sigma) as f32);
                motion.apply_f32(&noisy)
            })
            .collect();
        (moved, motion)
    };
    let (va, ma) = view(a, ra, &mut rng);
    let (vb, mb) = view(b, rb, &mut rng);
    let ((src, ms), (tgt, mt)) = if rng.random::<bool>() {
        ((va, ma), (vb, mb))
    } else {
        ((vb, mb), (va, ma))
    };
    PairSample {
        src,
        tgt,
        pose: mt.compose(&ms.inverse()),
        src_overlap: None,
        tgt_overlap: None,
        raw: None,
    }
}

/// One split: `pairs` view pairs of the scans `members`, pair `i` from scan `members[i % n]`.
#[derive(Debug, Clone)]
pub struct ScansDataset {
    pub scans: Arc<Vec<Scan>>,
    pub members: Vec<usize>,
    pub pairs: usize,
    pub views: ViewConfig,
    /// Separates the splits' random streams (validation and test use the same per-index seeds).
    pub stream: u64,
}

impl PairDataset for ScansDataset {
    fn len(&self) -> usize {
        self.pairs
    }

    fn get(&self, index: usize, seed: u64) -> Result<PairSample, String> {
        if index >= self.pairs {
            return Err(format!(
                "scans pair {index} out of range (the split has {})",
                self.pairs
            ));
        }
        let scan = &self.scans[self.members[index % self.members.len()]];
        Ok(make_views(scan, &self.views, mix_seed(&[seed, self.stream])))
    }
}

/// Which scans validate: `held_out` of them chosen by the seed, when at least one scan is left
/// to train on; otherwise none (validation then cuts its own views of the training scans, from
/// a random stream training never draws).
pub fn held_out(n: usize, held_out: usize, seed: u64) -> Vec<usize> {
    if held_out == 0 || n <= held_out {
        return Vec::new();
    }
    let mut order: Vec<usize> = (0..n).collect();
    rand::seq::SliceRandom::shuffle(
        order.as_mut_slice(),
        &mut ChaCha8Rng::seed_from_u64(mix_seed(&[seed, 0x4E1D])),
    );
    let mut out = order[..held_out].to_vec();
    out.sort_unstable();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use superreg_geometry::overlap::overlap_masks;

    /// A bumpy open box (floor and two walls), `n` points a face, like a room corner.
    fn corner(n: usize) -> Vec<[f32; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        (0..3 * n)
            .map(|i| {
                let (u, v) = (rng.random::<f32>() * 4.0, rng.random::<f32>() * 3.0);
                let bump = 0.1 * (3.0 * u).sin() * (2.0 * v).cos();
                match i % 3 {
                    0 => [u, v, bump],
                    1 => [u, bump, v],
                    _ => [bump, u * 0.75, v],
                }
            })
            .collect()
    }

    fn scan(points: Vec<[f32; 3]>) -> Scan {
        let grid = auto_voxel(&points, 1024).unwrap();
        let fine = voxel_subsample(&points, (grid / FINE_GRID) as f32);
        Scan {
            path: PathBuf::from("corner"),
            raw_points: points.len(),
            points: fine,
            grid,
        }
    }

    fn views(rotation: Rotation, noise: f64) -> ViewConfig {
        ViewConfig {
            overlap: [0.3, 0.7],
            rotation,
            noise,
            density: [0.6, 1.0],
        }
    }

    /// Without noise, the known pose puts every source point of the shared slab on a target
    /// point exactly; with noise, within a few standard deviations. The overlap ratio lands in
    /// the configured range, and the same seed gives the same pair.
    #[test]
    fn views_carry_an_exact_pose_and_the_configured_overlap() {
        let s = scan(corner(20_000));
        let up = Rotation::Yaw {
            up: [0.0, 0.0, 1.0],
            tilt_deg: 3.0,
        };
        for rotation in [Rotation::Any, up] {
            for seed in 0..12 {
                // Density 1: every slab point is in both views.
                let cfg = ViewConfig {
                    density: [1.0, 1.0],
                    ..views(rotation, 0.0)
                };
                let p = make_views(&s, &cfg, seed);
                let (m, _) = overlap_masks(&p.src, &p.tgt, &p.pose, 1e-4 * s.grid as f32);
                let (n_src, n_tgt) = (p.src.len(), p.tgt.len());
                let shared = m.iter().filter(|&&b| b).count();
                let ratio = shared as f64 / n_src.min(n_tgt) as f64;
                assert!(ratio > 0.3 - 0.02 && ratio < 0.7 + 0.02, "seed {seed}: overlap {ratio}");
                assert!(p.pose.rotation_angle() > 1e-3);
                // With noise of 0.2 cells the shared points stay within ~5 sigma of each other.
                let noisy = make_views(&s, &views(rotation, 0.2), seed);
                let tol = (5.0 * 0.2 * s.grid * 2f64.sqrt()) as f32;
                let (m, _) = overlap_masks(&noisy.src, &noisy.tgt, &noisy.pose, tol);
                let found = m.iter().filter(|&&b| b).count() as f64 / noisy.src.len() as f64;
                let expected = shared as f64 / n_src as f64;
                assert!(found > 0.6 * 0.95 * expected, "seed {seed}: {found} vs {expected}");
            }
        }
        let cfg = views(Rotation::Any, 0.1);
        assert_eq!(make_views(&s, &cfg, 5), make_views(&s, &cfg, 5));
        assert_ne!(make_views(&s, &cfg, 5).src, make_views(&s, &cfg, 6).src);
    }

    /// Upright scans turn about their up axis (plus the tilt); any-rotation views lie within
    /// the cube's cell of each other.
    #[test]
    fn upright_views_turn_mostly_about_the_up_axis() {
        let s = scan(corner(5_000));
        let up = [0.0, 1.0, 0.0];
        let cfg = views(Rotation::Yaw { up, tilt_deg: 2.0 }, 0.0);
        for seed in 0..20 {
            let p = make_views(&s, &cfg, seed);
            let u = p.pose.rotation * Vector3::from(up);
            let tilt = u.dot(&Vector3::from(up)).clamp(-1.0, 1.0).acos().to_degrees();
            assert!(tilt < 15.0, "seed {seed}: the up axis tilts by {tilt} deg");
        }
        // Any: the views apart by at most the cube's cell, and often by much of it.
        let angles: Vec<f64> = (0..40)
            .map(|seed| {
                make_views(&s, &views(Rotation::Any, 0.0), seed)
                    .pose
                    .rotation_angle()
                    .to_degrees()
            })
            .collect();
        assert!(angles.iter().all(|&a| a <= 62.8 + 1e-6), "{angles:?}");
        assert!(angles.iter().any(|&a| a > 40.0), "{angles:?}");
    }

    /// A flat street-like scan is upright about its short axis; a room corner is not; a folder
    /// needs every scan to agree.
    #[test]
    fn upright_folders_are_those_flat_about_one_axis() {
        let flat: Vec<[f32; 3]> = corner(3000)
            .iter()
            .map(|p| [p[0] * 10.0, p[2] * 8.0, p[1] * 0.5])
            .collect();
        let (street, room) = (scan(flat), scan(corner(3000)));
        assert_eq!(upright_axis(std::slice::from_ref(&street)), Some(2));
        assert_eq!(upright_axis(std::slice::from_ref(&room)), None);
        assert_eq!(upright_axis(&[street, room]), None);
        assert_eq!(upright_axis(&[]), None);
    }

    #[test]
    fn held_out_scans_leave_some_to_train_on() {
        assert_eq!(held_out(1, 1, 0), Vec::<usize>::new());
        assert_eq!(held_out(5, 0, 0), Vec::<usize>::new());
        let h = held_out(6, 2, 3);
        assert_eq!(h.len(), 2);
        assert_eq!(h, held_out(6, 2, 3));
        assert!(h.iter().all(|&i| i < 6));
    }

    /// A link back up the tree is walked once, not forever, and a file reached by two names is
    /// one file: two scans and a cycle list as two files, with the repeats counted.
    #[cfg(unix)]
    #[test]
    fn a_folder_with_a_link_cycle_lists_each_file_once() {
        let dir = std::env::temp_dir().join(format!("superreg-cycle-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("a")).unwrap();
        std::fs::write(dir.join("a/one.xyz"), "0 0 0\n").unwrap();
        std::fs::write(dir.join("two.xyz"), "1 1 1\n").unwrap();
        std::os::unix::fs::symlink(&dir, dir.join("a/up")).unwrap();
        std::os::unix::fs::symlink(dir.join("two.xyz"), dir.join("a/also-two.xyz")).unwrap();
        let mut files = Vec::new();
        let repeats = files_under(&dir, &mut files).unwrap();
        let names: Vec<String> = files
            .iter()
            .map(|p| p.strip_prefix(&dir).unwrap().display().to_string())
            .collect();
        assert_eq!(names, ["a/also-two.xyz", "a/one.xyz"]);
        assert_eq!(repeats, 2, "the link up and the second name of two.xyz");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
