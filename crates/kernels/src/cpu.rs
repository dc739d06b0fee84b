//! What this CPU runs, detected once per process: every kernel that has ISA variants asks here
//! (never `is_x86_feature_detected!` itself), so the choice is made in one place and a test
//! or a benchmark sees the same answer as the kernels.

use std::sync::OnceLock;

#[cfg(target_arch = "x86_64")]
use std::arch::{asm, x86_64::__cpuid_count};

/// The vector extensions the kernels are written for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Features {
    /// AVX-512 Foundation: the f32 GEMM, attention and aggregation kernels.
    pub avx512f: bool,
    /// AVX-512 BF16 (`vdpbf16ps`): the bf16 GEMM where there is no AMX.
    pub avx512bf16: bool,
    /// AVX2 with FMA: the f32 kernels on CPUs without AVX-512 (Zen 3, Haswell and later).
    pub avx2_fma: bool,
    /// AMX-BF16 with AMX-TILE, and the OS granted this process the tile state.
    pub amx_bf16: bool,
}

/// This CPU's features (detected on the first call).
pub fn features() -> Features {
    static FEATURES: OnceLock<Features> = OnceLock::new();
    *FEATURES.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Features {
    let avx512f = std::is_x86_feature_detected!("avx512f");
    Features {
        avx512f,
        avx512bf16: avx512f && std::is_x86_feature_detected!("avx512bf16"),
        avx2_fma: std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
        amx_bf16: avx512f && cpu_has_amx_bf16() && request_tile_state(),
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Features {
    Features::default()
}

/// CPUID leaf 7: EDX bit 22 is AMX-BF16, bit 24 AMX-TILE.
#[cfg(target_arch = "x86_64")]
fn cpu_has_amx_bf16() -> bool {
    #[allow(unused_unsafe)]
    // SAFETY: CPUID leaf 7 exists on every x86-64 CPU with AVX-512 (checked by the caller).
    let edx = unsafe { __cpuid_count(7, 0) }.edx;
    edx >> 22 & 1 == 1 && edx >> 24 & 1 == 1
}

/// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`: Linux hands out the AMX tile state
/// only on request, once per process; 0 when granted.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_state() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: a plain system call; it changes only this process's permitted xsave features.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_state() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The detection is stable and consistent: BF16 and AMX come only with AVX-512, and every
    /// AVX-512 CPU also has AVX2 + FMA.
    #[test]
    fn features_are_detected_once_and_consistent() {
        let f = features();
        assert_eq!(f, features());
        assert!(!f.avx512bf16 || f.avx512f);
        assert!(!f.amx_bf16 || f.avx512f);
        assert!(!f.avx512f || f.avx2_fma);
        eprintln!("{f:?}");
    }
}
