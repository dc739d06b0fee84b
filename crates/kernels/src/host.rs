//! The one place values leave the device for the host. On burn-ndarray the fused CPU kernels
//! read and write the arrays directly (going through `TensorData` converts element by element
//! at ~50 ns per value there: 70 ms for a 4 x 4 x 300 x 300 attention map); on every other
//! backend a read is a device -> host transfer, and each one is counted here ([`transfers`]),
//! so a test can hold a training step to the reads it is allowed (the Kabsch blocks and the
//! logged scalars).

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use std::sync::atomic::{AtomicU64, Ordering};

use burn::backend::{Backend, TensorMetadata, tensor::FloatTensor};
use burn::tensor::{Int, Shape, Tensor, TensorData, try_read_sync};

#[cfg(feature = "ndarray")]
mod nd {
    use burn_ndarray::NdArrayTensor;
    use ndarray::{ArcArray, IxDyn};

    pub fn to_vec(t: &NdArrayTensor) -> Option<Vec<f32>> {
        let NdArrayTensor::F32(storage) = t else { return None };
        let view = storage.view();
        Some(match view.as_slice() {
            Some(s) => s.to_vec(),
            None => view.iter().copied().collect(),
        })
    }

    pub fn as_slice(t: &NdArrayTensor) -> Option<&[f32]> {
        let NdArrayTensor::F32(storage) = t else { return None };
        storage.view().to_slice()
    }

    pub fn from_vec(values: Vec<f32>, shape: &[usize]) -> NdArrayTensor {
        NdArrayTensor::from(ArcArray::from_shape_vec(IxDyn(shape), values).expect("values match the shape"))
    }
}

/// Runs `f` on a worker of rayon's pool, the calling thread waiting for it. A forward or
/// backward pass is thousands of small parallel ops (a demo pair's are a few microseconds
/// each): called from a thread outside the pool, each op is injected into the pool and the
/// caller sleeps on a futex until it ends (a fifth of a demo training step was the kernel's
/// scheduler); from a worker they fork and join on rayon's fast path. On a worker
/// already, `f` runs in place.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    rayon::scope(|_| f())
}

static READS: AtomicU64 = AtomicU64::new(0);
static VALUES: AtomicU64 = AtomicU64::new(0);

/// Device -> host reads since the process started (or since [`reset_transfers`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Transfers {
    /// Reads, each a synchronisation with the device.
    pub reads: u64,
    /// Values read, summed over the reads.
    pub values: u64,
}

/// The reads counted so far. The counters are process-wide: a test that asserts on them
/// runs alone in its binary or takes the difference around single-threaded work.
pub fn transfers() -> Transfers {
    Transfers {
        reads: READS.load(Ordering::SeqCst),
        values: VALUES.load(Ordering::SeqCst),
    }
}

pub fn reset_transfers() {
    READS.store(0, Ordering::SeqCst);
    VALUES.store(0, Ordering::SeqCst);
}

fn count(values: usize) {
    READS.fetch_add(1, Ordering::SeqCst);
    VALUES.fetch_add(values as u64, Ordering::SeqCst);
}

/// The values of a float primitive in row-major order, as f32 (a counted transfer except on
/// burn-ndarray's f32 arrays, which are host memory already).
pub fn read<B: Backend>(t: FloatTensor<B>) -> Vec<f32> {
    #[cfg(feature = "ndarray")]
    if let Some(v) = (&t as &dyn std::any::Any)
        .downcast_ref::<burn_ndarray::NdArrayTensor>()
        .and_then(nd::to_vec)
    {
        return v;
    }
    let msg = "reading a tensor to the host failed";
    let data = try_read_sync(B::float_into_data(t)).expect(msg).expect(msg);
    count(data.num_elements());
    data.convert::<f32>().into_vec::<f32>().expect(msg)
}

/// The values of a float primitive in row-major order, borrowed where they are burn-ndarray's
/// contiguous f32 array (no copy), otherwise [`read`] of a clone.
pub fn values<B: Backend>(t: &FloatTensor<B>) -> std::borrow::Cow<'_, [f32]> {
    #[cfg(feature = "ndarray")]
    if let Some(v) = (t as &dyn std::any::Any)
        .downcast_ref::<burn_ndarray::NdArrayTensor>()
        .and_then(nd::as_slice)
    {
        return std::borrow::Cow::Borrowed(v);
    }
    std::borrow::Cow::Owned(read::<B>(t.clone()))
}

/// [`read`] in f64 (the Kabsch blocks are solved in f64).
pub fn read_f64<B: Backend>(t: FloatTensor<B>) -> Vec<f64> {
    let msg = "reading a tensor to the host failed";
    let data = try_read_sync(B::float_into_data(t)).expect(msg).expect(msg);
    count(data.num_elements());
    data.convert::<f64>().into_vec::<f64>().expect(msg)
}

/// A tensor of `shape` with `values`, on the device and in the float type of `like`.
pub fn write<B: Backend>(values: Vec<f32>, shape: &[usize], like: &FloatTensor<B>) -> FloatTensor<B> {
    #[cfg(feature = "ndarray")]
    if like.dtype() == burn::tensor::DType::F32
        && std::any::TypeId::of::<FloatTensor<B>>() == std::any::TypeId::of::<burn_ndarray::NdArrayTensor>()
    {
        let boxed: Box<dyn std::any::Any> = Box::new(nd::from_vec(values, shape));
        return *boxed.downcast::<FloatTensor<B>>().expect("the type ids match");
    }
    let data = TensorData::new(values, Shape::from(shape.to_vec())).convert_dtype(like.dtype());
    B::float_from_data(data, &like.device())
}

/// The values of a float tensor, row-major, as f32 (one counted read).
pub fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    let data = t.into_data();
    count(data.num_elements());
    data.convert::<f32>()
        .into_vec::<f32>()
        .expect("a float tensor reads as f32")
}

/// [`floats`] in f64.
pub fn floats_f64<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    let data = t.into_data();
    count(data.num_elements());
    data.convert::<f64>()
        .into_vec::<f64>()
        .expect("a float tensor reads as f64")
}

/// The values of an index tensor (one counted read).
pub fn indices<const D: usize>(t: Tensor<D, Int>) -> Vec<u32> {
    let data = t.into_data();
    count(data.num_elements());
    let v = data
        .convert::<i64>()
        .into_vec::<i64>()
        .expect("an int tensor reads as i64");
    v.into_iter().map(|i| i as u32).collect()
}

/// An index tensor on `device` from host indices (an upload; not counted).
pub fn index_tensor(values: &[u32], device: &burn::tensor::Device) -> Tensor<1, Int> {
    Tensor::from_data(
        TensorData::new(values.iter().map(|&v| v as i64).collect::<Vec<_>>(), [values.len()]),
        device,
    )
}
/// Waits until `t` is computed (lazy backends queue work) by reading one element back (a
/// counted transfer: only timed passes do it).
pub fn sync<const D: usize>(t: &Tensor<D>) {
    if t.dims().contains(&0) {
        return;
    }
    let ranges: [std::ops::Range<usize>; D] = std::array::from_fn(|_| 0..1);
    let _ = floats(t.clone().slice(ranges));
}
