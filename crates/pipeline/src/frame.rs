//! The frame a pair is registered in: how the user's clouds, in whatever units and wherever
//! they lie, are put in the units and the place the checkpoint's model was trained in
//! ([`ScaleRule`]). Each rule is a pure function of the two clouds, so a crop, a translation or
//! a change of units of the pair moves neither the scale nor the relative pose more than the
//! rule says.

use anyhow::Result;
use superreg_geometry::neighbors::median_spacing;
use superreg_geometry::scale::PairFrame;

/// How a pair is mapped into the model's units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScaleRule {
    /// The clouds as given (metric checkpoints: 3DMatch, KITTI, or `--scale none`).
    AsGiven,
    /// The checkpoint's automatic grid: each cloud centred, one unit from both clouds' own
    /// grids ([`PairFrame::auto`]).
    Auto { points: usize },
    /// Object-scale checkpoints (demo, ModelNet: fixed-size samples in the unit sphere): each
    /// cloud thinned to the training point count if larger; a pair whose median spacing is
    /// within [`KEEP_SCALE`] of the training clouds' (recorded in the checkpoint) is taken at its scale,
    /// another scaled to that spacing; both clouds are moved by one vector, the target's
    /// bounding-box centre, unless their centres are further apart than [`MAX_OFFSET`]. A crop
    /// or a translation of the pair moves neither the scale nor the relative pose.
    Spacing { spacing: f64, points: usize },
    /// The former object rule, kept to compare with: one centre and scale for both clouds,
    /// their joint centroid and the largest distance from it (as the ModelNet release
    /// normalises a whole shape; a crop or a translation between the clouds changes it).
    Extent,
}

impl ScaleRule {
    pub fn name(&self) -> &'static str {
        match self {
            ScaleRule::AsGiven => "none",
            ScaleRule::Auto { .. } => "auto",
            ScaleRule::Spacing { .. } => "spacing",
            ScaleRule::Extent => "extent",
        }
    }
}

/// Every `len / points`-th point (the first `points` of a regular stride), or all of them.
fn thin(cloud: &[[f32; 3]], points: usize) -> Vec<[f32; 3]> {
    if cloud.len() <= points || points == 0 {
        return cloud.to_vec();
    }
    (0..points).map(|i| cloud[i * cloud.len() / points]).collect()
}

/// The joint centroid of two clouds and the largest distance from it.
fn extent_frame(src: &[[f32; 3]], tgt: &[[f32; 3]]) -> PairFrame {
    let all = || src.iter().chain(tgt);
    let n = (src.len() + tgt.len()).max(1) as f64;
    let centre: [f64; 3] = std::array::from_fn(|k| all().map(|p| p[k] as f64).sum::<f64>() / n);
    let scale = all()
        .map(|p| (0..3).map(|k| (p[k] as f64 - centre[k]).powi(2)).sum::<f64>().sqrt())
        .fold(0.0, f64::max);
    PairFrame {
        src_centre: centre,
        tgt_centre: centre,
        unit: if scale > 0.0 { scale } else { 1.0 },
    }
}

pub type Cloud = Vec<[f32; 3]>;

/// The spacing ratios (the pair's to the training clouds') that [`ScaleRule::Spacing`] takes
/// as the training scale. Measured with a demo checkpoint on 100 ModelNet-protocol pairs of
/// the real meshes, each pair scaled by a factor (BENCHMARKS.md, "The scale rule of object
/// checkpoints", has the rules side by side): pairs in the unit sphere come at
/// 0.65-1.11 and register best as they are; scaled by 0.7 (ratio ~0.56) still better as given
/// (57 against 51 pairs), by 0.5 or 2 (~0.4, ~1.6) better scaled (51 against 30 and 40).
pub const KEEP_SCALE: (f64, f64) = (0.5, std::f64::consts::SQRT_2);

/// Model units between the two clouds' bounding-box centres beyond which
/// [`ScaleRule::Spacing`] brings the source's onto the target's: the object protocols move the
/// source by at most 0.5 a coordinate (0.87) and their crops move the centres by a little more
/// (at most 0.97 over 200 pairs), so a pair further apart than the unit sphere's radius is no
/// pose the model has seen.
pub const MAX_OFFSET: f64 = 1.0;

/// The centre of a cloud's axis-aligned bounding box (finite points).
fn box_centre(points: &[[f32; 3]]) -> [f64; 3] {
    superreg_geometry::cloud::Bounds::of(points).map_or([0.0; 3], |b| b.centre())
}

/// The frame of a pair under `rule` (`voxel` in input units overrides the automatic grid), and
/// the clouds to register in it (thinned for [`ScaleRule::Spacing`]).
pub fn frame(
    rule: ScaleRule,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    voxel: Option<f64>,
) -> Result<(PairFrame, Cloud, Cloud)> {
    let origin = PairFrame {
        src_centre: [0.0; 3],
        tgt_centre: [0.0; 3],
        unit: 1.0,
    };
    Ok(match rule {
        ScaleRule::AsGiven => (origin, src.to_vec(), tgt.to_vec()),
        ScaleRule::Auto { points } => {
            let f = match voxel {
                Some(v) => PairFrame::with_unit(src, tgt, v),
                None => PairFrame::auto(src, tgt, points).map_err(anyhow::Error::msg)?,
            };
            (f, src.to_vec(), tgt.to_vec())
        }
        ScaleRule::Spacing { spacing, points } => {
            let (s, t) = (thin(src, points), thin(tgt, points));
            let sp = |c: &[[f32; 3]], which: &str| {
                median_spacing(c, 50_000)
                    .filter(|v| *v > 0.0)
                    .ok_or_else(|| anyhow::anyhow!("the {which} cloud has no two distinct points"))
            };
            let ratio = (sp(&s, "source")? * sp(&t, "target")?).sqrt() / spacing;
            let unit = if (KEEP_SCALE.0..=KEEP_SCALE.1).contains(&ratio) {
                1.0
            } else {
                ratio
            };
            let (bs, bt) = (box_centre(&s), box_centre(&t));
            let apart = (0..3).map(|k| (bs[k] - bt[k]).powi(2)).sum::<f64>().sqrt() / unit;
            let frame = PairFrame {
                src_centre: if apart > MAX_OFFSET { bs } else { bt },
                tgt_centre: bt,
                unit,
            };
            (frame, s, t)
        }
        ScaleRule::Extent => (extent_frame(src, tgt), src.to_vec(), tgt.to_vec()),
    })
}
