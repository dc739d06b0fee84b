//! `register`: one pair of the user's clouds through a checkpoint. Inputs are resampled to the
//! checkpoint's density when asked (or when its config voxelizes its inputs), checked against
//! it, capped in superpoints so a huge cloud cannot exhaust memory, and optionally refined by
//! ICP.

use std::time::Instant;

use anyhow::{Result, bail};
use burn::tensor::Device;
use serde::Serialize;
use superreg_geometry::icp::{IcpConfig, icp_point_to_point};
use superreg_geometry::neighbors::median_spacing;
use superreg_geometry::voxel::voxel_subsample;
use superreg_model::RegistrationModel;
use superreg_model::model::StageTimes;

use crate::config::Config;
use crate::inspect::density_hint;
use crate::pipeline::{batch, pyramids};

/// Options of one registration.
#[derive(Debug, Clone, Default)]
pub struct RegisterOptions {
    /// Resample both clouds on this grid first (`None`: the config's input voxelization).
    pub voxel: Option<f64>,
    /// Refine the estimate by point-to-point ICP on the resampled clouds.
    pub refine_icp: bool,
    /// Refuse clouds with more superpoints than this.
    pub max_superpoints: usize,
    /// Register in the unit sphere of both clouds ([`Normalization`]) and map the transform
    /// back to the input units (the default for object-scale checkpoints: [`object_scale`]).
    pub normalize: bool,
}

/// Whether a checkpoint's dataset is object-scale (its clouds live in the unit sphere: the
/// demo shapes, ModelNet / ModelLoNet), so a user's part in millimetres needs normalising.
pub fn object_scale(cfg: &Config) -> bool {
    cfg.dataset.as_ref().is_some_and(|d| d.benchmark().object_scale())
}

/// One centre and scale for both clouds, as the ModelNet release normalises its shapes into
/// the unit sphere: the centroid of the two clouds' points together, and the largest distance
/// from it. `x -> (x - centre) / scale`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Normalization {
    pub centre: [f64; 3],
    pub scale: f64,
}

impl Normalization {
    pub fn of(src: &[[f32; 3]], tgt: &[[f32; 3]]) -> Normalization {
        let all = || src.iter().chain(tgt);
        let n = (src.len() + tgt.len()).max(1) as f64;
        let centre: [f64; 3] = std::array::from_fn(|k| all().map(|p| p[k] as f64).sum::<f64>() / n);
        let scale = all()
            .map(|p| (0..3).map(|k| (p[k] as f64 - centre[k]).powi(2)).sum::<f64>().sqrt())
            .fold(0.0, f64::max);
        Normalization {
            centre,
            scale: if scale > 0.0 { scale } else { 1.0 },
        }
    }

    fn apply(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let c = self.centre;
        points
            .iter()
            .map(|p| std::array::from_fn(|k| ((p[k] as f64 - c[k]) / self.scale) as f32))
            .collect()
    }

    fn restore(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|k| (p[k] as f64 * self.scale + self.centre[k]) as f32)
    }

    /// A transform between normalised clouds, `(R, t')`, in the input units:
    /// `x -> R x + scale t' + c - R c`.
    fn restore_transform(&self, m: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
        let mut out = *m;
        for (i, row) in out.iter_mut().enumerate().take(3) {
            let rc: f64 = (0..3).map(|k| m[i][k] * self.centre[k]).sum();
            row[3] = self.scale * m[i][3] + self.centre[i] - rc;
        }
        out
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct RegisterTimes {
    pub preprocess: f64,
    pub backbone: f64,
    pub transformer: f64,
    pub matching: f64,
    pub solve: f64,
    pub refine: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Registration {
    /// Source into target, row-major 4x4.
    pub transform: [[f64; 4]; 4],
    /// The network's estimate before any refinement.
    pub network_transform: [[f64; 4]; 4],
    pub superpoints: [usize; 2],
    pub correspondences: usize,
    pub mean_weight: f64,
    /// Mean predicted overlap probability of the source and target superpoints.
    pub predicted_overlap: [f64; 2],
    pub icp_fitness: Option<f64>,
    /// The centre and scale the clouds were registered at, when normalised.
    pub normalization: Option<Normalization>,
    pub warnings: Vec<String>,
    pub times: RegisterTimes,
    /// The kept correspondences' source superpoints (source frame) and weights.
    #[serde(skip)]
    pub kept_points: Vec<([f32; 3], f32)>,
}

/// Warnings when a cloud's density is off the checkpoint's (with the voxel size that fits).
fn density_warnings(name: &str, points: &[[f32; 3]], dl: f64) -> Vec<String> {
    let Some(spacing) = median_spacing(points, 50_000) else {
        return Vec::new();
    };
    let kept = voxel_subsample(points, dl as f32).len() as f64 / points.len().max(1) as f64;
    let (suggest, hint) = density_hint(spacing, kept, dl);
    match suggest {
        Some(v) => vec![format!("{name}: {hint} (--voxel {v})")],
        None if spacing > 2.0 * dl => vec![format!("{name}: {hint}")],
        None => Vec::new(),
    }
}

fn sigmoid_mean(logits: Vec<f32>) -> f64 {
    logits.iter().map(|&z| 1.0 / (1.0 + (-z as f64).exp())).sum::<f64>() / logits.len().max(1) as f64
}

/// Registers `src` onto `tgt` with `model` (trained with `cfg`); with `opts.normalize`, in
/// the clouds' common unit sphere, the transform (and the kept points) back in input units.
pub fn register(
    cfg: &Config,
    model: &RegistrationModel,
    device: &Device,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    opts: &RegisterOptions,
) -> Result<Registration> {
    let norm = opts.normalize.then(|| Normalization::of(src, tgt));
    let normalised = norm.map(|n| (n.apply(src), n.apply(tgt)));
    let (src, tgt) = match &normalised {
        Some((s, t)) => (s.as_slice(), t.as_slice()),
        None => (src, tgt),
    };
    let unit = norm.map_or(1.0, |n| n.scale);
    if src.len() < 3 || tgt.len() < 3 {
        bail!(
            "each cloud needs at least 3 finite points (source {}, target {})",
            src.len(),
            tgt.len()
        );
    }
    let clock = Instant::now();
    let dl = cfg.preprocessing.first_subsampling_dl;
    let voxel = opts
        .voxel
        .map(|v| v / unit)
        .or(cfg.preprocessing.voxelize_input.then_some(dl));
    let (s, t) = match voxel {
        Some(v) => (voxel_subsample(src, v as f32), voxel_subsample(tgt, v as f32)),
        None => (src.to_vec(), tgt.to_vec()),
    };
    let mut warnings = density_warnings("source", &s, dl);
    warnings.extend(density_warnings("target", &t, dl));
    let mut pcfg = cfg.pyramid();
    pcfg.voxelize_input = false;
    let pyr = pyramids(&[(&s, &t)], &pcfg)?;
    let counts = [
        pyr[0].levels.last().map_or(0, |l| l.points.len()),
        pyr[1].levels.last().map_or(0, |l| l.points.len()),
    ];
    if counts.iter().any(|&c| c > opts.max_superpoints) {
        bail!(
            "{} and {} superpoints exceed the cap of {} (the cloud is much larger than the checkpoint's scale): \
             crop it, or resample it with a larger --voxel, or raise --max-superpoints",
            counts[0],
            counts[1],
            opts.max_superpoints
        );
    }
    if counts.iter().any(|&c| c < 8) {
        warnings.push(format!(
            "only {counts:?} superpoints: the cloud is small for this checkpoint's grid ({:.3}); expect a poor estimate",
            dl * 2f64.powi(cfg.preprocessing.num_levels as i32 - 1)
        ));
    }
    let preprocess = clock.elapsed().as_secs_f64();
    let mut st = StageTimes::default();
    let out = model.forward_timed(&batch(&pyr, device), Some(&mut st));
    let net = out.head.host_poses()[0];
    let kept = &out.head.pairs[0].kept;
    let w = crate::benchmark::host_weights(&kept.weights);
    let sp = out.src.host_points(0);
    let kept_points = kept
        .host_indices()
        .0
        .iter()
        .zip(&w)
        .map(|(&i, &wt)| (sp[i as usize], wt))
        .collect();
    let logits = |sp: &superreg_model::output::Superpoints| {
        let n = sp.lengths[0];
        superreg_model::host::floats(sp.overlap_logits.clone().slice([0..1, 0..n]))
    };
    let clock = Instant::now();
    let (pose, fitness) = if opts.refine_icp {
        let icp = IcpConfig {
            max_correspondence_distance: 2.0 * voxel.unwrap_or(dl),
            ..IcpConfig::default()
        };
        let r = icp_point_to_point(&s, &t, net, &icp);
        (r.pose, Some(r.fitness))
    } else {
        (net, None)
    };
    let mut r = Registration {
        transform: pose.to_rows4(),
        network_transform: net.to_rows4(),
        superpoints: counts,
        correspondences: kept.len(),
        mean_weight: w.iter().map(|&v| v as f64).sum::<f64>() / w.len().max(1) as f64,
        predicted_overlap: [sigmoid_mean(logits(&out.src)), sigmoid_mean(logits(&out.tgt))],
        icp_fitness: fitness,
        normalization: norm,
        warnings,
        times: RegisterTimes {
            preprocess,
            backbone: st.backbone,
            transformer: st.transformer,
            matching: st.matching,
            solve: st.solve,
            refine: if opts.refine_icp {
                clock.elapsed().as_secs_f64()
            } else {
                0.0
            },
        },
        kept_points,
    };
    if let Some(n) = norm {
        r.transform = n.restore_transform(&r.transform);
        r.network_transform = n.restore_transform(&r.network_transform);
        for (p, _) in &mut r.kept_points {
            *p = n.restore(*p);
        }
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use superreg_data::PairDataset;
    use superreg_data::demo::{DemoDataset, Split};

    /// A pair scaled by 1000 and shifted registers, normalised, to the same rotation as the
    /// pair itself, with the translation in its own units: `t' = 1000 t + d - R d`.
    #[test]
    fn normalised_registration_is_invariant_to_units_and_position() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/demo.toml");
        let cfg = Config::load(std::path::Path::new(path)).unwrap();
        assert!(object_scale(&cfg));
        let device = superreg_model::inference_device();
        let model = cfg.model().init(&device);
        let pair = DemoDataset::new(Split::Test, 4, cfg.seed, 0.7).get(2, 7).unwrap();
        let d = [120.0, -35.5, 980.25];
        let far = |c: &[[f32; 3]]| -> Vec<[f32; 3]> {
            c.iter()
                .map(|p| std::array::from_fn(|k| (p[k] as f64 * 1000.0 + d[k]) as f32))
                .collect()
        };
        let opts = RegisterOptions {
            max_superpoints: 10_000,
            normalize: true,
            ..Default::default()
        };
        let a = register(&cfg, &model, &device, &pair.src, &pair.tgt, &opts).unwrap();
        let b = register(&cfg, &model, &device, &far(&pair.src), &far(&pair.tgt), &opts).unwrap();
        let (ra, rb) = (a.transform, b.transform);
        for i in 0..3 {
            for k in 0..3 {
                assert!(
                    (ra[i][k] - rb[i][k]).abs() < 1e-4,
                    "R[{i}][{k}]: {} vs {}",
                    ra[i][k],
                    rb[i][k]
                );
            }
            let rd: f64 = (0..3).map(|k| ra[i][k] * d[k]).sum();
            let want = 1000.0 * ra[i][3] + d[i] - rd;
            assert!(
                (rb[i][3] - want).abs() < 0.2,
                "t[{i}]: {} vs {want} (in thousandths of a unit)",
                rb[i][3]
            );
        }
        let n = b.normalization.expect("normalised");
        assert!((n.scale / a.normalization.unwrap().scale - 1000.0).abs() < 1e-2);
    }
}
