//! ONNX protobuf pieces made by hand — attributes, initialisers, value infos, nodes — with
//! the generated enums for element and attribute types, never their numbers. One place for
//! the compiler's own glue graphs ([`crate::passes::compose`]) and for every hand-made test
//! graph (`converter/tests/it/builder.rs`, the runtime suite's artifacts in
//! `tests/tests/runtime.rs`). It builds; it checks nothing (the passes and loaders do).

use onnx_protobuf::attribute_proto::AttributeType;
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::{dimension::Value as DimValue, Dimension};
use onnx_protobuf::type_proto::{Tensor as TensorType, Value as TypeValue};
use onnx_protobuf::{AttributeProto, GraphProto, NodeProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto};

/// One axis of a value info's shape.
#[derive(Clone, Copy, Debug)]
pub enum Extent<'a> {
    Fixed(i64),
    Symbol(&'a str),
}

fn attr(name: &str, t: AttributeType) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.into();
    a.type_ = t.into();
    a
}

pub fn attr_int(name: &str, v: i64) -> AttributeProto {
    let mut a = attr(name, AttributeType::INT);
    a.i = v;
    a
}

pub fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    let mut a = attr(name, AttributeType::INTS);
    a.ints = v.to_vec();
    a
}

pub fn attr_float(name: &str, v: f32) -> AttributeProto {
    let mut a = attr(name, AttributeType::FLOAT);
    a.f = v;
    a
}

pub fn attr_str(name: &str, v: &str) -> AttributeProto {
    let mut a = attr(name, AttributeType::STRING);
    a.s = v.as_bytes().to_vec();
    a
}

pub fn attr_graph(name: &str, g: GraphProto) -> AttributeProto {
    let mut a = attr(name, AttributeType::GRAPH);
    a.g = Some(g).into();
    a
}

/// An element-type attribute, e.g. `Cast`'s `to`.
pub fn attr_type(name: &str, t: DataType) -> AttributeProto {
    attr_int(name, t as i64)
}

fn tensor(name: &str, dims: &[i64], t: DataType, raw: Vec<u8>) -> TensorProto {
    let mut x = TensorProto::new();
    x.name = name.into();
    x.dims = dims.to_vec();
    x.data_type = t as i32;
    x.raw_data = raw;
    x
}

/// A float32 initialiser (little-endian `raw_data`).
pub fn tensor_f32(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
    tensor(
        name,
        dims,
        DataType::FLOAT,
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

pub fn tensor_f64(name: &str, dims: &[i64], v: &[f64]) -> TensorProto {
    tensor(
        name,
        dims,
        DataType::DOUBLE,
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

pub fn tensor_i64(name: &str, dims: &[i64], v: &[i64]) -> TensorProto {
    tensor(
        name,
        dims,
        DataType::INT64,
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

pub fn tensor_u8(name: &str, dims: &[i64], v: &[u8]) -> TensorProto {
    tensor(name, dims, DataType::UINT8, v.to_vec())
}

/// A tensor value info of element type `t`.
pub fn value_info(name: &str, t: DataType, dims: &[Extent]) -> ValueInfoProto {
    let mut shape = TensorShapeProto::new();
    for d in dims {
        let mut dim = Dimension::new();
        dim.value = Some(match d {
            Extent::Fixed(n) => DimValue::DimValue(*n),
            Extent::Symbol(s) => DimValue::DimParam(s.to_string()),
        });
        shape.dim.push(dim);
    }
    let mut tt = TensorType::new();
    tt.elem_type = t as i32;
    tt.shape = Some(shape).into();
    let mut ty = TypeProto::new();
    ty.value = Some(TypeValue::TensorType(tt));
    let mut v = ValueInfoProto::new();
    v.name = name.into();
    v.type_ = Some(ty).into();
    v
}

/// A value info whose axes are all fixed.
pub fn value_info_fixed(name: &str, t: DataType, dims: &[i64]) -> ValueInfoProto {
    let dims: Vec<Extent> = dims.iter().map(|&d| Extent::Fixed(d)).collect();
    value_info(name, t, &dims)
}

pub fn node(op: &str, name: &str, inputs: &[&str], outputs: &[&str], attrs: Vec<AttributeProto>) -> NodeProto {
    let mut n = NodeProto::new();
    n.op_type = op.into();
    n.name = name.into();
    n.input = inputs.iter().map(|s| s.to_string()).collect();
    n.output = outputs.iter().map(|s| s.to_string()).collect();
    n.attribute = attrs;
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_enums_give_the_onnx_numbers() {
        // onnx.proto3: FLOAT = 1, UINT8 = 2, INT64 = 7, DOUBLE = 11; INT = 2, INTS = 7, GRAPH = 5
        assert_eq!(tensor_f32("a", &[1], &[1.0]).data_type, 1);
        assert_eq!(tensor_u8("a", &[1], &[1]).data_type, 2);
        assert_eq!(tensor_i64("a", &[1], &[1]).data_type, 7);
        assert_eq!(tensor_f64("a", &[], &[1.0]).data_type, 11);
        assert_eq!(attr_int("to", 1).type_.value(), 2);
        assert_eq!(attr_ints("axes", &[1]).type_.value(), 7);
        assert_eq!(attr_graph("then_branch", GraphProto::new()).type_.value(), 5);
        assert_eq!(attr_type("to", DataType::DOUBLE).i, 11);
        assert_eq!(
            tensor_f32("w", &[2], &[1.0, -2.0]).raw_data,
            [0, 0, 128, 63, 0, 0, 0, 192]
        );
    }
}
