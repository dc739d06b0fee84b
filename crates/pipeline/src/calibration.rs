//! The confidence's calibration, one per checkpoint. The evidence of a registration
//! ([`crate::confidence::Evidence`]) ranks results well whatever the checkpoint, but how much a
//! given agreement means depends on the model: one logistic fit shared by every checkpoint
//! flagged every right result of a short scans run as likely wrong. So `train` ends by
//! registering its own validation pairs as `register` does and fitting the logistic model on
//! them, with the global fit as its prior (Newton's method on the likelihood plus a Gaussian
//! pull towards the global weights, which keeps separable evidence finite and lets a run whose
//! validation pairs were all right move the fit only as far as they tell); the fit, what it was
//! fit on and the flag's threshold go into the checkpoint. The figures that
//! judge it (AUROC, the Brier score, a reliability table) are taken on pairs no fit has seen.

use nalgebra::{Matrix4, Vector4};
use serde::{Deserialize, Serialize};

use crate::confidence::{Evidence, auroc};

/// The precision the "likely wrong" flag is set for: of the results it flags on the fit's
/// pairs, at least this share was wrong.
pub const FLAG_PRECISION: f64 = 0.9;

/// A logistic model of the evidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Weights on (agreement, inlier ratio, residual in grid cells).
    pub weights: [f64; 3],
    pub bias: f64,
    /// What it was fit on, in words.
    pub fit_on: String,
    /// The fit's pairs, and how many of them were right.
    pub pairs: usize,
    pub right: usize,
    /// A result whose confidence is below this is reported as likely wrong.
    pub likely_wrong_below: f64,
}

impl Calibration {
    /// The fit every checkpoint without its own uses: `scripts/confidence.py fit` on 256 demo
    /// validation pairs and the own-scans benchmark's object views, room pairs and sweep pairs,
    /// each set weighted equally.
    pub fn global() -> Calibration {
        Calibration {
            weights: [23.95, 1.07, -6.49],
            bias: 0.18,
            fit_on: "the global fit (demo and own-scans pairs of several checkpoints)".into(),
            pairs: 0,
            right: 0,
            likely_wrong_below: 0.5,
        }
    }

    /// The probability that the result with this evidence is right.
    pub fn probability(&self, e: &Evidence) -> f64 {
        let x = features(e);
        let z = self.bias + (0..3).map(|k| self.weights[k] * x[k]).sum::<f64>();
        1.0 / (1.0 + (-z).exp())
    }
}

/// The logistic model's inputs: scale-free shares and the residual over the grid cell.
pub fn features(e: &Evidence) -> [f64; 3] {
    let residual = if e.cell > 0.0 { e.residual / e.cell } else { 1.0 };
    [e.agreement, e.inlier_ratio, residual]
}

/// The prior's weight: a Gaussian on each parameter about the global fit's, in units of the
/// log-likelihood's sum (a tenth of one pair's evidence a parameter).
const PRIOR: f64 = 0.1;

/// Fits the logistic model on `(evidence, right)` rows by Newton's method, the global fit as
/// its prior; `None` without rows. The flag's threshold is the highest at which the fit's
/// flagged rows are wrong at [`FLAG_PRECISION`] or more (0.5 when none is: a run whose
/// validation pairs were all right).
pub fn fit(rows: &[(Evidence, bool)], fit_on: String) -> Option<Calibration> {
    if rows.is_empty() {
        return None;
    }
    let right = rows.iter().filter(|r| r.1).count();
    let g = Calibration::global();
    let prior = Vector4::new(g.weights[0], g.weights[1], g.weights[2], g.bias);
    let x: Vec<Vector4<f64>> = rows
        .iter()
        .map(|(e, _)| {
            let f = features(e);
            Vector4::new(f[0], f[1], f[2], 1.0)
        })
        .collect();
    let y: Vec<f64> = rows.iter().map(|r| r.1 as u8 as f64).collect();
    let ridge = Vector4::repeat(PRIOR);
    let objective = |b: &Vector4<f64>| -> f64 {
        let nll: f64 = x
            .iter()
            .zip(&y)
            .map(|(xi, yi)| {
                let z = b.dot(xi);
                // log(1 + e^z) - y z, stably.
                z.max(0.0) + (-z.abs()).exp().ln_1p() - yi * z
            })
            .sum();
        nll + 0.5 * (0..4).map(|k| ridge[k] * (b[k] - prior[k]).powi(2)).sum::<f64>()
    };
    let mut beta = prior;
    for _ in 0..100 {
        let mut g = ridge.component_mul(&(beta - prior));
        let mut h = Matrix4::from_diagonal(&ridge);
        for (xi, yi) in x.iter().zip(&y) {
            let p = 1.0 / (1.0 + (-beta.dot(xi)).exp());
            g += xi * (p - yi);
            h += xi * xi.transpose() * (p * (1.0 - p)).max(1e-12);
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&g)) else {
            break;
        };
        let (before, mut t) = (objective(&beta), 1.0);
        while t > 1e-6 && objective(&(beta - step * t)) > before {
            t /= 2.0;
        }
        beta -= step * t;
        if (step * t).norm() < 1e-10 {
            break;
        }
    }
    let mut cal = Calibration {
        weights: [beta[0], beta[1], beta[2]],
        bias: beta[3],
        fit_on,
        pairs: rows.len(),
        right,
        likely_wrong_below: 0.5,
    };
    let p: Vec<f64> = rows.iter().map(|(e, _)| cal.probability(e)).collect();
    let labels: Vec<bool> = rows.iter().map(|r| r.1).collect();
    cal.likely_wrong_below = flag_threshold(&p, &labels).unwrap_or(0.5);
    Some(cal)
}

/// The highest threshold `t` (between two of the probabilities) at which the rows below it
/// are wrong at [`FLAG_PRECISION`] or more.
fn flag_threshold(p: &[f64], right: &[bool]) -> Option<f64> {
    let mut order: Vec<usize> = (0..p.len()).collect();
    order.sort_by(|&a, &b| p[a].total_cmp(&p[b]));
    let (mut wrong, mut best) = (0usize, None);
    for (n, &i) in order.iter().enumerate() {
        wrong += !right[i] as usize;
        let next = order.get(n + 1).map_or(1.0, |&j| p[j]);
        if next > p[i] && wrong as f64 >= FLAG_PRECISION * (n + 1) as f64 {
            best = Some((p[i] + next) / 2.0);
        }
    }
    best
}

/// The mean squared difference between the probabilities and what happened.
pub fn brier(p: &[f64], right: &[bool]) -> f64 {
    p.iter()
        .zip(right)
        .map(|(p, &y)| (p - y as u8 as f64).powi(2))
        .sum::<f64>()
        / p.len().max(1) as f64
}

/// One bin of a reliability table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bin {
    pub from: f64,
    pub to: f64,
    pub pairs: usize,
    /// The mean confidence of its pairs, and the share of them that was right.
    pub confidence: f64,
    pub observed: f64,
}

/// The reliability table: `bins` equal bins of confidence, each with its pairs' mean confidence
/// and their observed success (empty bins included, with zeros).
pub fn reliability(p: &[f64], right: &[bool], bins: usize) -> Vec<Bin> {
    (0..bins)
        .map(|k| {
            let (from, to) = (k as f64 / bins as f64, (k + 1) as f64 / bins as f64);
            let inside: Vec<usize> = (0..p.len())
                .filter(|&i| p[i] >= from && (p[i] < to || (k + 1 == bins && p[i] <= to)))
                .collect();
            let n = inside.len() as f64;
            let mean = |f: &dyn Fn(usize) -> f64| {
                if inside.is_empty() {
                    0.0
                } else {
                    inside.iter().map(|&i| f(i)).sum::<f64>() / n
                }
            };
            Bin {
                from,
                to,
                pairs: inside.len(),
                confidence: mean(&|i| p[i]),
                observed: mean(&|i| right[i] as u8 as f64),
            }
        })
        .collect()
}

/// How a calibration does on pairs it was not fit on.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Judged {
    pub pairs: usize,
    pub right: usize,
    pub auroc: Option<f64>,
    pub brier: f64,
    /// Of the results flagged likely wrong, the share that was wrong (`None`: none flagged),
    /// and how many were flagged.
    pub flag_precision: Option<f64>,
    pub flagged: usize,
    pub reliability: Vec<Bin>,
}

/// Judges confidences `p` of results that were `right` or not, with the flag below `below`.
pub fn judge(p: &[f64], right: &[bool], below: f64) -> Judged {
    let flagged: Vec<usize> = (0..p.len()).filter(|&i| p[i] < below).collect();
    Judged {
        pairs: p.len(),
        right: right.iter().filter(|&&r| r).count(),
        auroc: auroc(p, right),
        brier: brier(p, right),
        flag_precision: (!flagged.is_empty())
            .then(|| flagged.iter().filter(|&&i| !right[i]).count() as f64 / flagged.len() as f64),
        flagged: flagged.len(),
        reliability: reliability(p, right, 10),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn evidence(agreement: f64) -> Evidence {
        Evidence {
            agreement,
            agreeing: 0,
            all_agreement: 0.0,
            inlier_ratio: 0.5,
            residual: 0.5,
            cell: 1.0,
        }
    }

    /// Rows drawn from a known logistic model: the fit recovers its weight on the agreement
    /// (the other features constant, so their weights and the bias share one direction), and
    /// its probabilities are calibrated: each reliability bin's observed success near its
    /// mean confidence.
    #[test]
    fn the_fit_recovers_a_known_logistic_model() {
        let truth = |a: f64| 1.0 / (1.0 + (-(8.0 * a - 3.0)).exp());
        // Deterministic "draws": for each agreement, right in proportion to the truth.
        let mut rows = Vec::new();
        for k in 0..100 {
            let a = k as f64 / 100.0;
            let n_right = (truth(a) * 40.0).round() as usize;
            for r in 0..40 {
                rows.push((evidence(a), r < n_right));
            }
        }
        let cal = fit(&rows, "test".into()).unwrap();
        assert!((cal.weights[0] - 8.0).abs() < 0.3, "{:?}", cal.weights);
        let z = |a: f64| cal.bias + cal.weights[0] * a + cal.weights[1] * 0.5 + cal.weights[2] * 0.5;
        assert!((z(0.0) + 3.0).abs() < 0.2, "{}", z(0.0));
        let p: Vec<f64> = rows.iter().map(|(e, _)| cal.probability(e)).collect();
        let right: Vec<bool> = rows.iter().map(|r| r.1).collect();
        for b in reliability(&p, &right, 10).iter().filter(|b| b.pairs >= 20) {
            assert!((b.confidence - b.observed).abs() < 0.05, "{b:?}");
        }
        // The flag: below it, at least 90 % of the fit's rows were wrong.
        let below: Vec<usize> = (0..p.len()).filter(|&i| p[i] < cal.likely_wrong_below).collect();
        let wrong = below.iter().filter(|&&i| !right[i]).count() as f64;
        assert!(!below.is_empty() && wrong / below.len() as f64 >= FLAG_PRECISION);
    }

    /// Separable evidence keeps finite weights; pairs that were all right raise the
    /// confidence of every result above the global fit's, by as much as they tell, and leave
    /// the flag at 0.5; no rows, no fit.
    #[test]
    fn separable_or_one_sided_evidence_moves_the_prior_only_so_far() {
        let rows: Vec<(Evidence, bool)> = (0..20).map(|k| (evidence(k as f64 / 20.0), k >= 10)).collect();
        let cal = fit(&rows, "separable".into()).unwrap();
        assert!(cal.weights.iter().all(|w| w.is_finite()) && cal.bias.is_finite());
        assert!(cal.probability(&evidence(0.9)) > 0.9 && cal.probability(&evidence(0.1)) < 0.1);
        let all_right: Vec<(Evidence, bool)> = (0..100).map(|k| (evidence(0.05 + k as f64 / 250.0), true)).collect();
        let cal = fit(&all_right, "one class".into()).unwrap();
        let global = Calibration::global();
        for (e, _) in &all_right {
            assert!(cal.probability(e) > global.probability(e));
        }
        assert!(
            cal.weights
                .iter()
                .chain([&cal.bias])
                .all(|w| w.is_finite() && w.abs() < 100.0),
            "{cal:?}"
        );
        assert_eq!(cal.likely_wrong_below, 0.5);
        assert_eq!(fit(&[], "nothing".into()), None);
    }

    #[test]
    fn brier_and_bins_by_hand() {
        let p = [0.05, 0.15, 0.95, 0.85];
        let y = [false, true, true, true];
        assert!((brier(&p, &y) - (0.0025 + 0.7225 + 0.0025 + 0.0225) / 4.0).abs() < 1e-12);
        let bins = reliability(&p, &y, 10);
        assert_eq!(bins.len(), 10);
        assert_eq!(
            (bins[0].pairs, bins[1].pairs, bins[8].pairs, bins[9].pairs),
            (1, 1, 1, 1)
        );
        assert_eq!((bins[0].observed, bins[1].observed), (0.0, 1.0));
        let j = judge(&p, &y, 0.1);
        assert_eq!((j.flagged, j.flag_precision), (1, Some(1.0)));
        assert_eq!(j.auroc, Some(1.0));
    }

    /// The evidence of a right result: most strong matches agree, most of the source fits.
    const GOOD: Evidence = Evidence {
        agreement: 0.6,
        agreeing: 60,
        all_agreement: 0.5,
        inlier_ratio: 0.7,
        residual: 0.03,
        cell: 0.1,
    };

    #[test]
    fn the_confidence_rises_with_the_evidence() {
        let good = GOOD;
        let bad = Evidence {
            agreement: 0.05,
            inlier_ratio: 0.3,
            residual: 0.06,
            ..good
        };
        assert!(
            Calibration::global().probability(&good) > 0.99
                && Calibration::global().probability(&bad) < Calibration::global().likely_wrong_below
        );
        let loose = Evidence { residual: 0.09, ..good };
        assert!(Calibration::global().probability(&loose) < Calibration::global().probability(&good));
        // Scale-free: the same pair in millimetres.
        let mm = Evidence {
            residual: 30.0,
            cell: 100.0,
            ..good
        };
        assert!((Calibration::global().probability(&mm) - Calibration::global().probability(&good)).abs() < 1e-12);
    }

    /// A pose that puts the source nowhere near the target has no evidence, and reads so (it
    /// once read as a perfect residual of 0, and a confidence of 0.54).
    #[test]
    fn no_evidence_is_no_confidence() {
        let none = Evidence {
            agreement: 0.0,
            agreeing: 0,
            all_agreement: 0.0,
            inlier_ratio: 0.0,
            residual: 0.02,
            cell: 0.02,
        };
        assert!(Calibration::global().probability(&none) < 0.01);
    }

    #[test]
    fn the_global_fit_is_the_one_register_used() {
        let e = GOOD;
        let z: f64 = 23.95 * 0.6 + 1.07 * 0.7 - 6.49 * 0.3 + 0.18;
        assert!((Calibration::global().probability(&e) - 1.0 / (1.0 + (-z).exp())).abs() < 1e-12);
    }
}
