//! One query of the inference aggregation on AVX-512. A neighbour's influences on the (up to
//! 16) kernel points are one vector: three broadcast differences, a square root, a clamp. A
//! neighbour no kernel point reaches is dropped there. The `[K, C]` output is then summed 16
//! channels at a time in K registers, each neighbour's 16 features loaded once and multiplied
//! by K broadcast influences, so the output is written once instead of once per neighbour.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::sites::Conv;

/// Whether the CPU runs this kernel.
pub fn available() -> bool {
    crate::cpu::features().avx512f
}

/// Kernel sizes this kernel is built for: KPConv's 15-point disposition, the size of every
/// configuration (the accumulators are a fixed register block).
pub fn fits(kernel: usize) -> bool {
    kernel == KP
}

const KP: usize = 15;

/// Query `q` of the convolution: writes its row `[K * C]`. `scratch` holds at least
/// `16 * limit` values, `slots` any capacity.
///
/// # Safety
/// The CPU has AVX-512F ([`available`]), the kernel has 15 points ([`fits`]), `conv.f` holds
/// `supports * c` values and `row` `15 * c`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub unsafe fn query(conv: &Conv, q: usize, row: &mut [f32], scratch: &mut [f32], slots: &mut Vec<usize>) {
    let (s, f, c) = (conv.sites, conv.f, conv.c);
    let nb = &s.neighbors[q * s.limit..(q + 1) * s.limit];
    debug_assert!(s.kernel.len() == KP && row.len() == KP * c && scratch.len() >= 16 * nb.len());
    // The kernel's coordinates in lanes; lane 15 sits beyond any reach.
    let far = [1e6f32; 3];
    let lane = |a: usize| {
        let mut v = [0.0f32; 16];
        for (i, p) in s.kernel.iter().chain(std::iter::once(&far)).enumerate() {
            v[i] = p[a];
        }
        // SAFETY: 16 values.
        unsafe { _mm512_loadu_ps(v.as_ptr()) }
    };
    let (kx, ky, kz) = (lane(0), lane(1), lane(2));
    let one = _mm512_set1_ps(1.0);
    let extent = _mm512_set1_ps(s.extent);
    let zero = _mm512_setzero_ps();
    let p = s.query[q];
    slots.clear();
    let mut count = 0usize;
    for &j in nb {
        let j = j as usize;
        let Some(sp) = s.support.get(j) else { continue };
        count += conv.positive[j] as usize;
        // As the portable path: (s - q) - k, squares summed in order, 1 - d / extent.
        let dx = _mm512_sub_ps(_mm512_set1_ps(sp[0] - p[0]), kx);
        let dy = _mm512_sub_ps(_mm512_set1_ps(sp[1] - p[1]), ky);
        let dz = _mm512_sub_ps(_mm512_set1_ps(sp[2] - p[2]), kz);
        let d2 = _mm512_add_ps(
            _mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)),
            _mm512_mul_ps(dz, dz),
        );
        let h = _mm512_max_ps(_mm512_sub_ps(one, _mm512_div_ps(_mm512_sqrt_ps(d2), extent)), zero);
        if _mm512_cmp_ps_mask::<_CMP_GT_OQ>(h, zero) == 0 {
            continue;
        }
        // SAFETY: `scratch` holds 16 values per neighbour.
        unsafe { _mm512_storeu_ps(scratch.as_mut_ptr().add(16 * slots.len()), h) };
        slots.push(j);
    }
    let inv = _mm512_set1_ps(1.0 / count.max(1) as f32);
    let (fp, hp, out) = (f.as_ptr(), scratch.as_ptr(), row.as_mut_ptr());
    for c0 in (0..c).step_by(16) {
        let mask = crate::simd::lane_mask(c - c0);
        let mut acc = [zero; KP];
        for (n, &j) in slots.iter().enumerate() {
            // SAFETY: channels c0.. of row j, masked to the row's end; influences of slot n.
            unsafe {
                let fv = _mm512_maskz_loadu_ps(mask, fp.add(j * c + c0));
                for (ki, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_fmadd_ps(_mm512_set1_ps(*hp.add(16 * n + ki)), fv, *a);
                }
            }
        }
        for (ki, a) in acc.iter().enumerate() {
            // SAFETY: channels c0.. of kernel row ki of the output, masked to its end.
            unsafe { _mm512_mask_storeu_ps(out.add(ki * c + c0), mask, _mm512_mul_ps(*a, inv)) };
        }
    }
}

/// Never called off x86-64 ([`available`] is false there).
#[cfg(not(target_arch = "x86_64"))]
pub unsafe fn query(_: &Conv, _: usize, _: &mut [f32], _: &mut [f32], _: &mut Vec<usize>) {
    unreachable!("the AVX-512 aggregation runs on x86-64 only")
}
