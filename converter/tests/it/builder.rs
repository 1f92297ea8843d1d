//! A small builder for test graphs (float32 tensors, a handful of ops), so cases read as
//! the graph they describe rather than as protobuf literals.

use onnx_protobuf::tensor_shape_proto::{dimension::Value as D, Dimension};
use onnx_protobuf::type_proto::{Tensor as TT, Value as TV};
use onnx_protobuf::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
};

pub struct G {
    pub m: ModelProto,
}

pub fn vi(name: &str, elem: i32, dims: &[i64]) -> ValueInfoProto {
    let mut shape = TensorShapeProto::new();
    for &d in dims {
        let mut dim = Dimension::new();
        dim.value = Some(if d < 0 { D::DimParam("batch".into()) } else { D::DimValue(d) });
        shape.dim.push(dim);
    }
    let mut tt = TT::new();
    tt.elem_type = elem;
    tt.shape = Some(shape).into();
    let mut t = TypeProto::new();
    t.value = Some(TV::TensorType(tt));
    let mut v = ValueInfoProto::new();
    v.name = name.into();
    v.type_ = Some(t).into();
    v
}

pub fn f32_tensor(name: &str, dims: &[i64], data: &[f32]) -> TensorProto {
    let mut t = TensorProto::new();
    t.name = name.into();
    t.dims = dims.to_vec();
    t.data_type = 1;
    t.raw_data = data.iter().flat_map(|x| x.to_le_bytes()).collect();
    t
}

pub fn node(op: &str, name: &str, inputs: &[&str], outputs: &[&str]) -> NodeProto {
    let mut n = NodeProto::new();
    n.op_type = op.into();
    n.name = name.into();
    n.input = inputs.iter().map(|s| s.to_string()).collect();
    n.output = outputs.iter().map(|s| s.to_string()).collect();
    n
}

pub fn kv(k: &str, v: &str) -> StringStringEntryProto {
    let mut e = StringStringEntryProto::new();
    e.key = k.into();
    e.value = v.into();
    e
}

pub fn graph_attr(name: &str, g: GraphProto) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.into();
    a.type_ = protobuf::EnumOrUnknown::from_i32(5); // GRAPH
    a.g = Some(g).into();
    a
}

impl G {
    pub fn new() -> G {
        let mut m = ModelProto::new();
        m.ir_version = 8;
        m.producer_name = "builder".into();
        let mut op = OperatorSetIdProto::new();
        op.version = 17;
        m.opset_import.push(op);
        m.graph = Some(GraphProto::new()).into();
        m.graph.as_mut().unwrap().name = "g".into();
        G { m }
    }
    fn g(&mut self) -> &mut GraphProto {
        self.m.graph.as_mut().unwrap()
    }
    pub fn input(mut self, name: &str, dims: &[i64]) -> G {
        self.g().input.push(vi(name, 1, dims));
        self
    }
    pub fn output(mut self, name: &str, dims: &[i64]) -> G {
        self.g().output.push(vi(name, 1, dims));
        self
    }
    pub fn init(mut self, name: &str, dims: &[i64], data: &[f32]) -> G {
        self.g().initializer.push(f32_tensor(name, dims, data));
        self
    }
    pub fn node(mut self, op: &str, name: &str, inputs: &[&str], outputs: &[&str]) -> G {
        self.g().node.push(node(op, name, inputs, outputs));
        self
    }
    pub fn push_node(mut self, n: NodeProto) -> G {
        self.g().node.push(n);
        self
    }
    pub fn value_info(mut self, name: &str, dims: &[i64]) -> G {
        self.g().value_info.push(vi(name, 1, dims));
        self
    }
    pub fn opset(mut self, domain: &str, version: i64) -> G {
        let mut op = OperatorSetIdProto::new();
        op.domain = domain.into();
        op.version = version;
        self.m.opset_import.push(op);
        self
    }
    pub fn build(self) -> ModelProto {
        self.m
    }
}

/// Deterministic text dump of a model's graph, for golden files.
pub fn dump(m: &ModelProto) -> String {
    let g = m.graph.as_ref().unwrap();
    let mut s = String::new();
    let names = |v: &[ValueInfoProto]| v.iter().map(|x| x.name.clone()).collect::<Vec<_>>().join(", ");
    s += &format!("inputs: {}\n", names(&g.input));
    s += &format!("outputs: {}\n", names(&g.output));
    for n in &g.node {
        let dom = if n.domain.is_empty() { String::new() } else { format!("{}::", n.domain) };
        s += &format!("node {} = {dom}{}({}) -> {}", n.name, n.op_type, n.input.join(", "), n.output.join(", "));
        if !n.metadata_props.is_empty() {
            let md: Vec<String> = n.metadata_props.iter().map(|p| format!("{}={}", p.key, p.value)).collect();
            s += &format!(" meta[{}]", md.join(","));
        }
        if !n.overload.is_empty() {
            s += &format!(" overload={}", n.overload);
        }
        s += "\n";
    }
    for t in &g.initializer {
        s += &format!("initializer {} {:?}\n", t.name, t.dims);
    }
    s += &format!("value_info: {}\n", names(&g.value_info));
    let ops: Vec<String> = m.opset_import.iter().map(|o| format!("{}:{}", if o.domain.is_empty() { "ai.onnx" } else { &o.domain }, o.version)).collect();
    s += &format!("opsets: {}\n", ops.join(", "));
    let fs: Vec<String> = m.functions.iter().map(|f| format!("{}::{}", f.domain, f.name)).collect();
    s += &format!("functions: {}\n", fs.join(", "));
    s
}
