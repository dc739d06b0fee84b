//! KITTI odometry registration: success is RRE < 5 degrees and RTE < 2 m, with RTE the
//! residual translation of the reference code's `se3_compare`.

use super::mean;
use super::pose::{residual_translation_error, rotation_error_deg};
use crate::transform::Rigid;

pub const MAX_RRE_DEG: f64 = 5.0;
pub const MAX_RTE_M: f64 = 2.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KittiPair {
    pub rre_deg: f64,
    pub rte_m: f64,
    pub success: bool,
}

pub fn kitti_pair(est: &Rigid, gt: &Rigid) -> KittiPair {
    let rre_deg = rotation_error_deg(est, gt);
    let rte_m = residual_translation_error(est, gt);
    KittiPair {
        rre_deg,
        rte_m,
        success: rre_deg < MAX_RRE_DEG && rte_m < MAX_RTE_M,
    }
}

/// Recall over all pairs; RRE and RTE are means over the pairs that pass both tests (the
/// paper's code; Predator averages each over the pairs passing its own test instead).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KittiSummary {
    pub pairs: usize,
    pub recall: f64,
    pub rre_deg: Option<f64>,
    pub rte_m: Option<f64>,
}

pub fn kitti_summary(pairs: &[KittiPair]) -> KittiSummary {
    let ok: Vec<&KittiPair> = pairs.iter().filter(|p| p.success).collect();
    KittiSummary {
        pairs: pairs.len(),
        recall: if pairs.is_empty() {
            0.0
        } else {
            ok.len() as f64 / pairs.len() as f64
        },
        rre_deg: mean(&ok.iter().map(|p| p.rre_deg).collect::<Vec<_>>()),
        rte_m: mean(&ok.iter().map(|p| p.rte_m).collect::<Vec<_>>()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn success_needs_both_thresholds() {
        let gt = Rigid::from_translation([10.0, 0.0, 0.0]);
        let good = Rigid::from_translation([11.0, 0.0, 0.0]);
        let far = Rigid::from_translation([12.5, 0.0, 0.0]);
        let twisted = Rigid {
            translation: gt.translation,
            ..Rigid::from_axis_angle([0.0, 0.0, 1.0], 6f64.to_radians())
        };
        let res: Vec<KittiPair> = [good, far, twisted].iter().map(|e| kitti_pair(e, &gt)).collect();
        assert_eq!(
            res.iter().map(|r| r.success).collect::<Vec<_>>(),
            vec![true, false, false]
        );
        let s = kitti_summary(&res);
        assert!((s.recall - 1.0 / 3.0).abs() < 1e-12);
        assert!((s.rte_m.unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(s.rre_deg, Some(0.0));
    }
}
