//! Rewriting declared input/output shapes.
//!
//! Invariant: only the `type.tensor_type.shape` of the named graph inputs/outputs
//! changes; intermediate `value_info` shapes that could contradict the new shape are
//! dropped (shape information is optional in ONNX; runtimes re-infer it).

use onnx_protobuf::tensor_shape_proto::dimension::Value as DimValue;
use onnx_protobuf::type_proto::Value as TypeValue;
use onnx_protobuf::{ModelProto, ValueInfoProto};

use crate::error::{Error, Result};

/// Set axis `axis` of graph input `name` to the fixed size `size`.
pub fn fix_input_dim(m: &mut ModelProto, name: &str, axis: usize, size: i64) -> Result<()> {
    let g = m
        .graph
        .as_mut()
        .ok_or_else(|| Error::Invalid("the model has no graph".into()))?;
    let vi = g
        .input
        .iter_mut()
        .find(|v| v.name == name)
        .ok_or_else(|| Error::Invalid(format!("no graph input '{name}'")))?;
    set_dim(vi, axis, DimValue::DimValue(size))
}

/// Set axis `axis` of a value's declared shape.
pub fn set_dim(vi: &mut ValueInfoProto, axis: usize, v: DimValue) -> Result<()> {
    let name = vi.name.clone();
    let t = vi.type_.as_mut().and_then(|t| match t.value.as_mut() {
        Some(TypeValue::TensorType(tt)) => Some(tt),
        _ => None,
    });
    let shape = t
        .and_then(|tt| tt.shape.as_mut())
        .ok_or_else(|| Error::Invalid(format!("'{name}' has no declared tensor shape")))?;
    let dim = shape
        .dim
        .get_mut(axis)
        .ok_or_else(|| Error::Invalid(format!("'{name}' has no axis {axis}")))?;
    dim.value = Some(v);
    Ok(())
}

/// Drop every intermediate value_info entry. Returns how many went.
pub fn drop_value_info(m: &mut ModelProto) -> usize {
    m.graph
        .as_mut()
        .map(|g| std::mem::take(&mut g.value_info).len())
        .unwrap_or(0)
}
