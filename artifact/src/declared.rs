//! What a model file itself declares: the names, element types and shapes of its graph
//! inputs (initializers excluded) and outputs, read with the generated ONNX protobuf types
//! before any backend sees the file. The loader compares them with the manifest, so a
//! manifest that lies about a model (a re-sealed edit, a file swapped for another graph)
//! is refused before anything is sized from it.

use onnx_protobuf::tensor_shape_proto::dimension::Value as DimValue;
use onnx_protobuf::type_proto::Value as TypeValue;
use onnx_protobuf::{ModelProto, ValueInfoProto};
use protobuf::Message;

use crate::manifest::{DType, Dim, TensorSpec};

/// The declared interface of one model file: (inputs, outputs).
pub type Interface = (Vec<TensorSpec>, Vec<TensorSpec>);

/// Decode `bytes` as an ONNX model and return its declared interface, or what is wrong.
pub fn interface(bytes: &[u8]) -> Result<Interface, String> {
    let mut is = protobuf::CodedInputStream::from_bytes(bytes);
    is.set_recursion_limit(64); // nested graphs recurse: hostile input must not blow the stack
    let mut m = ModelProto::new();
    m.merge_from(&mut is)
        .and_then(|_| is.check_eof())
        .map_err(|e| format!("not an ONNX model ({e})"))?;
    let g = m.graph.as_ref().ok_or("an ONNX model without a graph")?;
    let inits: std::collections::HashSet<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs = g
        .input
        .iter()
        .filter(|i| !inits.contains(i.name.as_str()))
        .map(spec)
        .collect::<Result<_, _>>()?;
    let outputs = g.output.iter().map(spec).collect::<Result<_, _>>()?;
    Ok((inputs, outputs))
}

/// A graph value's element type and declared dims (a dim with neither a value nor a
/// name is `?`), or `None` if it is not a tensor. The converter's inspect uses it too.
pub fn declared(v: &ValueInfoProto) -> Option<(i32, Vec<Dim>)> {
    match v.type_.as_ref().and_then(|t| t.value.as_ref()) {
        Some(TypeValue::TensorType(tt)) => {
            let dims = tt
                .shape
                .as_ref()
                .map(|s| {
                    s.dim
                        .iter()
                        .map(|d| match &d.value {
                            Some(DimValue::DimValue(n)) if *n >= 0 => Dim::Fixed(*n as u64),
                            Some(DimValue::DimParam(p)) => Dim::Symbol(p.clone()),
                            _ => Dim::Symbol("?".into()),
                        })
                        .collect()
                })
                .unwrap_or_default();
            Some((tt.elem_type, dims))
        }
        _ => None,
    }
}

fn spec(v: &ValueInfoProto) -> Result<TensorSpec, String> {
    let (et, shape) = declared(v).ok_or_else(|| format!("graph value '{}' is not a tensor", v.name))?;
    let dtype = match et {
        1 => DType::Float32,
        2 => DType::Uint8,
        7 => DType::Int64,
        other => {
            return Err(format!(
                "'{}' has ONNX element type {other}, not float32, uint8 or int64",
                v.name
            ))
        }
    };
    Ok(TensorSpec {
        name: v.name.clone(),
        dtype,
        shape,
    })
}
