//! Which scans of a large unordered folder to pair: each scan with the few the network scores
//! as overlapping it most. Every pair of scans goes through the transformer and the heads
//! only, from the features each scan has once (`map/edges`): tens of milliseconds a pair, where
//! a registration with its orientation search and ICP takes most of a second. The best
//! partners of every scan are then registered in full.

use std::collections::BTreeSet;

use superreg_model::output::ModelOutput;

use crate::progress::Progress;

/// The network's overlap score of a pair from its forward pass over the source's `turns`:
/// the largest, over the turns, geometric mean of both clouds' mean predicted overlap (the
/// overlap head, after the cross-attention between them).
pub(super) fn overlap_score(out: &ModelOutput, turns: usize) -> f64 {
    let mean = |sp: &superreg_model::output::Superpoints, k: usize| {
        let width = sp.overlap_logits.dims()[1];
        let n = sp.lengths[k];
        let logits = superreg_kernels::host::floats(sp.overlap_logits.clone().slice([k..k + 1, 0..width]));
        logits[..n]
            .iter()
            .map(|&z| 1.0 / (1.0 + (-z as f64).exp()))
            .sum::<f64>()
            / n.max(1) as f64
    };
    (0..turns)
        .map(|k| (mean(&out.src, k) * mean(&out.tgt, k)).sqrt())
        .fold(f64::NEG_INFINITY, f64::max)
}

/// Each of `n` scans' `k` best partners by `score` (the [`overlap_score`] of a pair, `None`
/// where a scan could not be prepared), as pairs `(from, to, false)` with `from < to`, each
/// once. A scan without scores is paired with one other, so that its pair reports why.
pub(super) fn partner_pairs(
    n: usize,
    k: usize,
    mut score_of: impl FnMut(usize, usize) -> Option<f64>,
) -> Vec<(usize, usize, bool)> {
    let progress = Progress::new((n * (n - 1) / 2) as u64, "scoring pairs");
    // Row-major, `n` by `n`.
    let mut score = vec![f64::NEG_INFINITY; n * n];
    for i in 0..n {
        for j in i + 1..n {
            if let Some(s) = score_of(i, j) {
                score[i * n + j] = s;
                score[j * n + i] = s;
            }
            progress.inc(1);
        }
    }
    progress.finish_and_clear();
    let mut pairs = BTreeSet::new();
    for i in 0..n {
        let mut others: Vec<usize> = (0..n).filter(|&j| j != i && score[i * n + j].is_finite()).collect();
        others.sort_by(|&a, &b| score[i * n + b].total_cmp(&score[i * n + a]).then(a.cmp(&b)));
        for &j in others.iter().take(k) {
            pairs.insert((i.min(j), i.max(j)));
        }
        if others.is_empty() {
            pairs.insert(if i == 0 { (0, 1) } else { (0, i) });
        }
    }
    tracing::info!(
        "{n} scans: each paired with its {k} best partners by the network's overlap score, {} pairs of {}",
        pairs.len(),
        n * (n - 1) / 2
    );
    pairs.into_iter().map(|(a, b)| (a, b, false)).collect()
}
