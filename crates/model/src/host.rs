//! Host access to tensors for the fused CPU kernels. On burn-ndarray the arrays are read and
//! written directly: going through `TensorData` converts element by element at ~50 ns per
//! value there (70 ms for a 4 x 4 x 300 x 300 attention map). Other backends transfer through
//! `TensorData`.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use burn::backend::{Backend, TensorMetadata, tensor::FloatTensor};
use burn::tensor::{Shape, TensorData, try_read_sync};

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

    pub fn from_vec(values: Vec<f32>, shape: &[usize]) -> NdArrayTensor {
        NdArrayTensor::from(ArcArray::from_shape_vec(IxDyn(shape), values).expect("values match the shape"))
    }
}

/// The values of a float tensor in row-major order, as f32.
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
    data.convert::<f32>().into_vec::<f32>().expect(msg)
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
