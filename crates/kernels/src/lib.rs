//! The kernels beneath superreg's learned layers, on a floor of their own: each module holds one
//! op's host kernel (burn-ndarray; AVX-512 / AMX, AVX2 + FMA or portable, chosen by [`cpu`],
//! which detects the CPU once), its device composition for the Cube backends and its
//! hand-written backward. Also here: the one place the backend is chosen ([`backend`]), the
//! one place values leave the device ([`host`]) and the matmul precision ([`precision`]).
//! Nothing here knows a layer: the model crate composes its modules from these.
//!
//! Floors, each importing only those below it: `cpu`, `backend`, `host`, `init` -> `simd`,
//! `gather`, `reduce` ->
//! `gemm` -> `dense`, `softmax`, the norms, `aggregate` -> `precision`, `argmax` (which reuses
//! `attention/avx512`'s row kernel), `pool` -> `attention`.

pub mod aggregate;
pub mod argmax;
pub mod attention;
pub mod backend;
pub mod cpu;
pub mod dense;
pub mod gather;
pub mod gemm;
pub mod host;
pub mod init;
pub mod instance_norm;
pub mod layer_norm;
pub mod pool;
pub mod precision;
pub mod reduce;
pub mod simd;
pub mod softmax;

pub use backend::{BACKEND, DeviceMemory, device_memory, inference_device, training_device};
