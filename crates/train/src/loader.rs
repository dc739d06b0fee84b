//! Batches for the model: samples from a dataset, their overlap labels lifted to the
//! superpoints, and the preprocessing pyramids, prepared by background workers ahead of the
//! model with a bounded queue and handed over in order (so a run is deterministic however
//! many workers there are).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::sync_channel;

use anyhow::{Result, anyhow};
use superreg_data::pyramid::{Pyramid, PyramidConfig, build_pyramid};
use superreg_data::{PairDataset, PairSample};
use superreg_geometry::cloud::is_finite;
use superreg_geometry::neighbors::median_spacing;
use superreg_geometry::overlap::overlap_masks;
use superreg_geometry::transform::Rigid;

use superreg_pipeline::prepare::{beyond_first_grid, first_grid};

/// One batch ready for the model (all sources first, then all targets).
#[derive(Debug, Clone)]
pub struct Prepared {
    pub indices: Vec<usize>,
    pub pyramids: Vec<Pyramid>,
    pub poses: Vec<Rigid>,
    /// Soft overlap labels of each pair's source and target superpoints.
    pub src_labels: Vec<Vec<f32>>,
    pub tgt_labels: Vec<Vec<f32>>,
}

/// Drops non-finite points (and their labels).
fn finite(points: Vec<[f32; 3]>, labels: Option<Vec<bool>>) -> (Vec<[f32; 3]>, Option<Vec<bool>>) {
    if points.iter().all(is_finite) {
        return (points, labels);
    }
    let keep: Vec<bool> = points.iter().map(is_finite).collect();
    let labels = labels.map(|l| l.into_iter().zip(&keep).filter(|(_, k)| **k).map(|(v, _)| v).collect());
    (
        points
            .into_iter()
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|(p, _)| p)
            .collect(),
        labels,
    )
}

/// Level-0 points and labels of one sample: with the automatic grid first put in the pair's
/// own frame (`PairFrame::auto`, the pose with it); voxelized when the config asks (labels are
/// then recomputed geometrically on the voxel centres), otherwise as given or computed at
/// `overlap_radius`.
fn level0(mut s: PairSample, cfg: &PyramidConfig, overlap_radius: f32) -> Result<Level0> {
    let (src, so) = finite(std::mem::take(&mut s.src), s.src_overlap.take());
    let (tgt, to) = finite(std::mem::take(&mut s.tgt), s.tgt_overlap.take());
    let (frame, src, tgt) = first_grid(cfg, &src, &tgt)?;
    let unit = frame.map(|f| {
        s.pose = f.to_model(&s.pose);
        f.unit
    });
    // The dataset's own labels hold while the points are the given ones (framing moves them
    // all alike); voxel centres get geometric labels.
    let masks = so
        .zip(to)
        .filter(|(a, b)| !cfg.voxelize_input && a.len() == src.len() && b.len() == tgt.len());
    let (so, to) = masks.unwrap_or_else(|| overlap_masks(&src, &tgt, &s.pose, overlap_radius));
    let f = |m: &[bool]| m.iter().map(|&b| b as u8 as f32).collect::<Vec<f32>>();
    let (sl, tl) = (f(&so), f(&to));
    s.src = src;
    s.tgt = tgt;
    s.src_overlap = Some(so);
    s.tgt_overlap = Some(to);
    Ok(Level0 {
        sample: s,
        src_labels: sl,
        tgt_labels: tl,
        unit,
    })
}

/// A sample at level 0: in model units, with its per-point overlap labels.
struct Level0 {
    sample: PairSample,
    src_labels: Vec<f32>,
    tgt_labels: Vec<f32>,
    /// Input units per model unit (the automatic grid).
    unit: Option<f64>,
}

/// The scale a model is trained at, measured on training pairs as the loader hands them over:
/// what `register` compares a user's clouds with. Kept in the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DataScale {
    /// Median level-0 points of a cloud.
    pub points: usize,
    /// Median of the clouds' median nearest-neighbour spacing at level 0, in model units.
    pub spacing: f64,
    /// With the automatic grid: the median input units per grid cell.
    pub unit: Option<f64>,
}

/// Training pairs [`data_scale`] measures.
pub const SCALE_SAMPLES: usize = 16;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// [`DataScale`] of `dataset` from its first [`SCALE_SAMPLES`] pairs (seeded by `seed`).
pub fn data_scale(dataset: &dyn PairDataset, cfg: &PyramidConfig, overlap_radius: f32, seed: u64) -> Result<DataScale> {
    let (mut points, mut spacing, mut units) = (Vec::new(), Vec::new(), Vec::new());
    for index in 0..dataset.len().min(SCALE_SAMPLES) {
        let sample = dataset
            .get(index, superreg_data::mix_seed(&[seed, 0x5CA1, index as u64]))
            .map_err(|e| anyhow!("pair {index}: {e}"))?;
        let l = level0(sample, cfg, overlap_radius).map_err(|e| anyhow!("pair {index}: {e}"))?;
        for c in [&l.sample.src, &l.sample.tgt] {
            points.push(c.len() as f64);
            spacing.extend(median_spacing(c, 20_000));
        }
        units.extend(l.unit);
    }
    Ok(DataScale {
        points: median(points) as usize,
        spacing: median(spacing),
        unit: (!units.is_empty()).then(|| median(units)),
    })
}

/// Loads and prepares the pairs `items` (`(index, seed)`) of `dataset`.
pub fn prepare(
    dataset: &dyn PairDataset,
    items: &[(usize, u64)],
    cfg: &PyramidConfig,
    overlap_radius: f32,
) -> Result<Prepared> {
    let level_cfg = beyond_first_grid(cfg);
    let mut out = Prepared {
        indices: Vec::new(),
        pyramids: Vec::new(),
        poses: Vec::new(),
        src_labels: Vec::new(),
        tgt_labels: Vec::new(),
    };
    let mut tgt_pyramids = Vec::new();
    for &(index, seed) in items {
        let sample = dataset.get(index, seed).map_err(|e| anyhow!("pair {index}: {e}"))?;
        let Level0 {
            sample,
            src_labels: sl,
            tgt_labels: tl,
            ..
        } = level0(sample, cfg, overlap_radius).map_err(|e| anyhow!("pair {index}: {e}"))?;
        let build = |c: &[[f32; 3]], which: &str| {
            build_pyramid(c, &level_cfg).map_err(|e| anyhow!("pair {index}, {which}: {e}"))
        };
        let (ps, pt) = rayon::join(|| build(&sample.src, "source"), || build(&sample.tgt, "target"));
        let (ps, pt) = (ps?, pt?);
        out.src_labels
            .push(ps.lift_labels(&sl).map_err(|e| anyhow!("pair {index}: {e}"))?);
        out.tgt_labels
            .push(pt.lift_labels(&tl).map_err(|e| anyhow!("pair {index}: {e}"))?);
        out.indices.push(index);
        out.poses.push(sample.pose);
        out.pyramids.push(ps);
        tgt_pyramids.push(pt);
    }
    out.pyramids.extend(tgt_pyramids);
    Ok(out)
}

/// Runs `make(0..jobs)` on `workers` background threads, at most `queue` results ahead, and
/// feeds the results to `consume` in job order on the calling thread. `consume` returns
/// `false` to stop early; the first error of either side ends the run.
pub fn prefetch<T: Send>(
    jobs: usize,
    workers: usize,
    queue: usize,
    make: impl Fn(usize) -> Result<T> + Sync,
    mut consume: impl FnMut(usize, T) -> Result<bool>,
) -> Result<()> {
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let (tx, rx) = sync_channel::<(usize, Result<T>)>(queue.max(1));
        for _ in 0..workers.max(1) {
            let tx = tx.clone();
            let (next, stop, make) = (&next, &stop, &make);
            scope.spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let job = next.fetch_add(1, Ordering::Relaxed);
                    if job >= jobs || tx.send((job, make(job))).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut pending = BTreeMap::new();
        let mut want = 0;
        let result = (|| {
            while want < jobs {
                while let Some(r) = pending.remove(&want) {
                    let keep_going = consume(want, r?)?;
                    want += 1;
                    if !keep_going {
                        return Ok(());
                    }
                }
                if want >= jobs {
                    break;
                }
                let (job, r) = rx.recv().map_err(|_| anyhow!("the data workers stopped early"))?;
                pending.insert(job, r);
            }
            Ok(())
        })();
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        result
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefetch_delivers_in_order_and_stops_early() {
        for workers in [1, 3] {
            let mut seen = Vec::new();
            prefetch(
                20,
                workers,
                2,
                |j| Ok(j * 10),
                |j, v| {
                    seen.push((j, v));
                    Ok(true)
                },
            )
            .unwrap();
            assert_eq!(seen, (0..20).map(|j| (j, j * 10)).collect::<Vec<_>>());
        }
        let mut count = 0;
        prefetch(1000, 2, 2, Ok, |_, _| {
            count += 1;
            Ok(count < 5)
        })
        .unwrap();
        assert_eq!(count, 5);
        let e = prefetch(
            10,
            2,
            2,
            |j| if j == 3 { Err(anyhow!("bad pair 3")) } else { Ok(j) },
            |_, _| Ok(true),
        );
        assert!(e.unwrap_err().to_string().contains("bad pair 3"));
    }
}
