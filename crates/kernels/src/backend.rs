//! The one place the compute backend is chosen, by cargo feature: `ndarray` (default, CPU),
//! `wgpu` (GPU through Vulkan/Metal/DX12) or `cuda` (NVIDIA through CubeCL's CUDA runtime).
//! When several are enabled the GPU one wins, `cuda` before `wgpu`; the other devices stay
//! constructible (`Device::ndarray()`, `Device::wgpu(..)`), which is how the tests compare them.
//!
//! The model has two implementations of its hot operations: fused host kernels for
//! burn-ndarray (whose arrays are host memory) and composed device operations for the Cube
//! backends (wgpu, CUDA), which never leave the device. [`uses_host_kernels`] picks between
//! them from the device a tensor lives on.

use burn::tensor::Device;

#[cfg(not(any(feature = "ndarray", feature = "wgpu", feature = "cuda")))]
compile_error!("superreg-model needs a backend: enable the `ndarray`, `wgpu` or `cuda` feature");

/// Name of the backend this build runs on.
#[cfg(feature = "cuda")]
pub const BACKEND: &str = "cuda";
#[cfg(all(feature = "wgpu", not(feature = "cuda")))]
pub const BACKEND: &str = "wgpu";
#[cfg(all(feature = "ndarray", not(any(feature = "wgpu", feature = "cuda"))))]
pub const BACKEND: &str = "ndarray";

/// Device for inference (`eval`, `register`): no autodiff bookkeeping.
#[cfg(feature = "cuda")]
pub fn inference_device() -> Device {
    Device::cuda(burn::tensor::DeviceIndex::Default)
}

/// Device for inference (`eval`, `register`): no autodiff bookkeeping.
#[cfg(all(feature = "wgpu", not(feature = "cuda")))]
pub fn inference_device() -> Device {
    Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)
}

/// Device for inference (`eval`, `register`): no autodiff bookkeeping.
#[cfg(all(feature = "ndarray", not(any(feature = "wgpu", feature = "cuda"))))]
#[allow(deprecated)] // burn-ndarray is deprecated upstream but faster than `flex` on our matmuls
pub fn inference_device() -> Device {
    Device::ndarray()
}

/// Device for training: the inference device with autodiff enabled.
pub fn training_device() -> Device {
    inference_device().autodiff()
}

/// Whether tensors on `device` (with or without autodiff) go through the fused host kernels
/// (burn-ndarray) rather than the composed device operations.
pub fn uses_host_kernels(device: &Device) -> bool {
    #[cfg(feature = "ndarray")]
    {
        matches!(
            device.clone().inner().as_dispatch(),
            burn::backend::DispatchDevice::NdArray(_)
        )
    }
    #[cfg(not(feature = "ndarray"))]
    {
        let _ = device;
        false
    }
}

/// What a device's allocator holds, in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceMemory {
    /// Live tensors now (padding excluded).
    pub in_use: u64,
    /// Reserved from the driver now: `in_use`, padding and pages kept for reuse.
    pub reserved: u64,
    /// The high-water mark: the most the paged pools held at once (at least `reserved`).
    pub peak: u64,
}

/// The allocator's state on a GPU device (waiting for the queued work first); `None` on the
/// host backends, which keep no pools of their own.
pub fn device_memory(device: &Device) -> Option<DeviceMemory> {
    let usage = device.memory_pool_usage()?;
    let peak = device
        .memory_pool_report()
        .map_or(0, |pools| pools.iter().map(|p| p.pages_peak * p.page_size).sum());
    Some(DeviceMemory {
        in_use: usage.bytes_in_use,
        reserved: usage.bytes_reserved,
        peak: peak.max(usage.bytes_reserved),
    })
}

#[cfg(test)]
mod tests {
    use burn::tensor::Tensor;

    #[test]
    fn backend_computes_a_matmul_and_its_gradient() {
        let device = super::training_device();
        let a = Tensor::<2>::from_floats([[1.0, 2.0], [3.0, 4.0]], &device).require_grad();
        let b = Tensor::<2>::from_floats([[5.0, 6.0], [7.0, 8.0]], &device);
        let c = a.clone().matmul(b);
        let got: Vec<f32> = c.clone().into_data().try_to_vec().unwrap();
        assert_eq!(got, vec![19.0, 22.0, 43.0, 50.0]);
        // d(sum(A B))/dA = 1 B^T: each row is the row sums of B.
        let grads = c.sum().backward();
        let g: Vec<f32> = a.grad(&grads).unwrap().into_data().try_to_vec().unwrap();
        assert_eq!(g, vec![11.0, 15.0, 11.0, 15.0]);
    }
}
