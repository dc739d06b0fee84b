//! Overlap masks and mutual correspondences of two clouds under a pose.

use crate::neighbors::KdIndex;
use crate::transform::Rigid;

/// Per-point flags: a source point overlaps when some target point lies within `radius` of it
/// after `pose` (source into target), and symmetrically for target points.
pub fn overlap_masks(src: &[[f32; 3]], tgt: &[[f32; 3]], pose: &Rigid, radius: f32) -> (Vec<bool>, Vec<bool>) {
    let moved: Vec<[f32; 3]> = src.iter().map(|p| pose.apply_f32(p)).collect();
    let r2 = radius * radius;
    let near = |index: &KdIndex, qs: &[[f32; 3]]| -> Vec<bool> {
        index
            .nearest(qs)
            .into_iter()
            .map(|h| h.is_some_and(|(_, d2)| d2 <= r2))
            .collect()
    };
    let src_mask = near(&KdIndex::new(tgt), &moved);
    let tgt_mask = near(&KdIndex::new(&moved), tgt);
    (src_mask, tgt_mask)
}

/// Pairs `(i, j)` where target `j` is the nearest to moved source `i`, source `i` is the
/// nearest to target `j`, and they are within `radius`.
pub fn mutual_correspondences(src: &[[f32; 3]], tgt: &[[f32; 3]], pose: &Rigid, radius: f32) -> Vec<(u32, u32)> {
    let moved: Vec<[f32; 3]> = src.iter().map(|p| pose.apply_f32(p)).collect();
    let fwd = KdIndex::new(tgt).nearest(&moved);
    let bwd = KdIndex::new(&moved).nearest(tgt);
    let r2 = radius * radius;
    fwd.iter()
        .enumerate()
        .filter_map(|(i, h)| {
            let (j, d2) = (*h)?;
            (d2 <= r2 && bwd[j as usize].is_some_and(|(k, _)| k as usize == i)).then_some((i as u32, j))
        })
        .collect()
}

/// Fraction of true flags.
pub fn fraction(mask: &[bool]) -> f64 {
    if mask.is_empty() {
        0.0
    } else {
        mask.iter().filter(|&&m| m).count() as f64 / mask.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_and_mutual_pairs() {
        let src = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let pose = Rigid::from_translation([1.0, 0.0, 0.0]);
        // Moved source: 1, 2, 6.
        let tgt = vec![[1.02, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]];
        let (sm, tm) = overlap_masks(&src, &tgt, &pose, 0.05);
        assert_eq!(sm, vec![true, true, false]);
        assert_eq!(tm, vec![true, true, false]);
        assert_eq!(mutual_correspondences(&src, &tgt, &pose, 0.05), vec![(0, 0), (1, 1)]);
        assert!((fraction(&sm) - 2.0 / 3.0).abs() < 1e-12);
    }
}
