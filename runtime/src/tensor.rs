//! A small owned tensor: the runtime's currency between frame sources, backends and
//! the policy. Row-major, no strides.

/// Element data of a [`Tensor`].
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    F32(Vec<f32>),
    U8(Vec<u8>),
    I64(Vec<i64>),
}

/// Row-major tensor with an explicit shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: TensorData,
}

/// Element types of the graphs' inputs and outputs (the manifest's, defined with it).
pub use monolift_artifact::DType;

impl Tensor {
    pub fn f32(shape: Vec<usize>, data: Vec<f32>) -> Tensor {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor {
            shape,
            data: TensorData::F32(data),
        }
    }

    pub fn u8(shape: Vec<usize>, data: Vec<u8>) -> Tensor {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor {
            shape,
            data: TensorData::U8(data),
        }
    }

    pub fn i64(shape: Vec<usize>, data: Vec<i64>) -> Tensor {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor {
            shape,
            data: TensorData::I64(data),
        }
    }

    pub fn dtype(&self) -> DType {
        match self.data {
            TensorData::F32(_) => DType::Float32,
            TensorData::U8(_) => DType::Uint8,
            TensorData::I64(_) => DType::Int64,
        }
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            TensorData::F32(v) => Some(v),
            _ => None,
        }
    }

    pub fn as_u8(&self) -> Option<&[u8]> {
        match &self.data {
            TensorData::U8(v) => Some(v),
            _ => None,
        }
    }

    /// Rows `start..start+n` along axis 0, as a new tensor.
    pub fn slice0(&self, start: usize, n: usize) -> Tensor {
        let row: usize = self.shape[1..].iter().product();
        let mut shape = self.shape.clone();
        shape[0] = n;
        let r = start * row..(start + n) * row;
        let data = match &self.data {
            TensorData::F32(v) => TensorData::F32(v[r].to_vec()),
            TensorData::U8(v) => TensorData::U8(v[r].to_vec()),
            TensorData::I64(v) => TensorData::I64(v[r].to_vec()),
        };
        Tensor { shape, data }
    }

    /// Largest absolute element-wise difference of two float (or two uint8) tensors of the
    /// same shape.
    pub fn max_abs_diff(&self, other: &Tensor) -> Option<f32> {
        if self.shape != other.shape {
            return None;
        }
        if let (Some(a), Some(b)) = (self.as_u8(), other.as_u8()) {
            return Some(a.iter().zip(b).map(|(x, y)| x.abs_diff(*y) as f32).fold(0.0, f32::max));
        }
        let (a, b) = (self.as_f32()?, other.as_f32()?);
        Some(a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max))
    }
}
