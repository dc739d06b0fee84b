//! What the registration pipeline is told about a model trained here: its scale rule, its
//! `[register]` settings, the orientation search it was trained for, and its confidence fit,
//! read from its config and checkpoint. The one place where a checkpoint becomes
//! [`RegisterOptions`], for `register`, `map`, `eval`, validation and Python alike.

use superreg_pipeline::calibration::Calibration;
use superreg_pipeline::frame::ScaleRule;
use superreg_pipeline::refine::ICP_ITERATIONS;
use superreg_pipeline::register::RegisterOptions;

use crate::checkpoint::{Checkpoint, TrainedOn};
use crate::config::Config;
use crate::loader::DataScale;

impl Config {
    /// The scale rule a checkpoint trained with this config at `scale` calls for.
    pub fn scale_rule(&self, scale: Option<&DataScale>) -> ScaleRule {
        if let Some(points) = self.preprocessing.auto_points() {
            return ScaleRule::Auto { points };
        }
        if !self.object_scale() {
            return ScaleRule::AsGiven;
        }
        match scale {
            Some(s) if s.spacing > 0.0 => ScaleRule::Spacing {
                spacing: s.spacing,
                points: s.points,
            },
            // A checkpoint from before the scale was recorded.
            _ => ScaleRule::Extent,
        }
    }

    /// What `register` does with a model still in training with this config: what it is
    /// `trained_on`, `vote` its network's own held-out success before ICP (`None`: the vote
    /// counts fully); the global confidence fit.
    pub fn register_options(&self, trained_on: Option<&TrainedOn>, vote: Option<f64>) -> RegisterOptions {
        RegisterOptions {
            voxel: None,
            refine: self.register.refine,
            icp_threshold: None,
            icp_iterations: ICP_ITERATIONS,
            init: None,
            max_superpoints: 5000,
            scale: self.scale_rule(trained_on.map(|t| &t.scale)),
            cube_search: trained_on.is_some_and(|t| t.cube_search),
            vote: vote.unwrap_or(1.0).clamp(0.0, 1.0),
            training_spacing: trained_on.map(|t| t.scale.spacing),
            calibration: Calibration::global(),
        }
    }
}

impl Checkpoint {
    /// What `register` does with this checkpoint unless told otherwise: its own scale rule,
    /// its config's `[register] refine`, the cube search it was trained for, ICP's defaults,
    /// its own confidence fit (else the global one).
    pub fn register_options(&self) -> RegisterOptions {
        RegisterOptions {
            calibration: self.header.calibration.clone().unwrap_or_else(Calibration::global),
            ..self.config.register_options(
                self.header.trained_on.as_ref(),
                self.header.position.best_network_success,
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use superreg_data::PairDataset;
    use superreg_data::demo::{DemoDataset, Split};
    use superreg_pipeline::calibration::Calibration;
    use superreg_pipeline::frame::ScaleRule;
    use superreg_pipeline::refine::{ICP_ITERATIONS, Refine};
    use superreg_pipeline::register::{RegisterOptions, Registration, register};

    use crate::config::Config;

    /// `t' = s t + d - R d`: the translation of a pair scaled by `s` and shifted by `d`.
    fn assert_same_up_to(a: &Registration, b: &Registration, s: f64, d: [f64; 3], tol: f64) {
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
            let want = s * ra[i][3] + d[i] - rd;
            assert!((rb[i][3] - want).abs() < tol * s, "t[{i}]: {} vs {want}", rb[i][3]);
        }
    }

    /// Under the object rules a pair registers to the same rotation, with the translation in
    /// its own units, whatever its units and position: in micrometres and in kilometres, both
    /// rescaled to the training spacing (the former extent rule: at any scale); and a pair at
    /// the training scale is taken as it is, moved as a whole.
    #[test]
    fn object_registration_is_invariant_to_units_and_position() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/demo.toml");
        let mut cfg = Config::load(std::path::Path::new(path)).unwrap();
        assert!(cfg.object_scale());
        // The untrained network's weights are near-ties that the dual softmax's product of two
        // normalisations breaks by rounding; the global softmax's argmax is the scores' own, so
        // the frames' invariance is checked where the matcher adds no rounding of its own.
        cfg.head.matcher.kind = superreg_model::matching::MatcherKind::GlobalSoftmax;
        let device = superreg_model::inference_device();
        let model = cfg.model().init(&device);
        let grid = cfg.model_grid();
        let pair = DemoDataset::new(Split::Test, 4, cfg.seed, 0.7).get(2, 7).unwrap();
        let d = [120.0, -35.5, 980.25];
        let moved = |c: &[[f32; 3]], s: f64, d: [f64; 3]| -> Vec<[f32; 3]> {
            c.iter()
                .map(|p| std::array::from_fn(|k| (p[k] as f64 * s + d[k]) as f32))
                .collect()
        };
        let spacing = ScaleRule::Spacing {
            spacing: 0.04,
            points: 717,
        };
        let opts = |scale| RegisterOptions {
            voxel: None,
            refine: Refine::None,
            icp_threshold: None,
            icp_iterations: ICP_ITERATIONS,
            init: None,
            max_superpoints: 10_000,
            scale,
            cube_search: false,
            vote: 1.0,
            training_spacing: None,
            calibration: Calibration::global(),
        };
        for (scale, small, large) in [(ScaleRule::Extent, 1.0, 1e3), (spacing, 1e-3, 1e3)] {
            let opts = opts(scale);
            let run = |s: f64, d: [f64; 3]| {
                let (src, tgt) = (moved(&pair.src, s, d), moved(&pair.tgt, s, d));
                register(&grid, &model, &device, &src, &tgt, &opts).unwrap()
            };
            let a = run(small, [0.0; 3]);
            let s = large / small;
            let b = run(large, d);
            assert_same_up_to(&a, &b, s, d, 2e-4);
            assert!((b.frame.unit / a.frame.unit - s).abs() < 1e-2 * s);
        }
        // At the training scale the spacing rule keeps the unit, and moves both clouds alike.
        let kept = register(&grid, &model, &device, &pair.src, &pair.tgt, &opts(spacing)).unwrap();
        assert_eq!(kept.frame.unit, 1.0);
        assert_eq!(kept.frame.src_centre, kept.frame.tgt_centre);
        // The target moved far from the source: the source's centre is brought to it.
        let far = moved(&pair.tgt, 1.0, [5.0, 0.0, 0.0]);
        let apart = register(&grid, &model, &device, &pair.src, &far, &opts(spacing)).unwrap();
        assert!((apart.frame.tgt_centre[0] - apart.frame.src_centre[0] - 5.0).abs() < 1.0);
    }
}
