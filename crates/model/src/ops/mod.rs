//! The fused operations beneath the learned layers: each module holds one op's host kernel
//! (burn-ndarray, AVX-512 / AVX2 / portable where it pays), its device composition for the
//! Cube backends and its hand-written backward. The layers (`kpconv`, `backbone`,
//! `transformer`, `matching`) call these; nothing here imports a layer.

pub mod aggregate;
pub mod argmax;
pub mod attention;
pub mod dense;
pub mod gemm;
pub mod instance_norm;
pub mod layer_norm;
pub mod pool;
pub mod simd;
pub mod softmax;
