//! A small builder for test graphs (float32 tensors, a handful of ops), so cases read as
//! the graph they describe rather than as protobuf literals; its pieces are
//! `monolift_converter::onnx_build`'s, which the compiler's own glue and the runtime suite
//! use too.

use monolift_converter::onnx_build::{self, value_info, Extent};
pub use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::{GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto, ValueInfoProto};

pub struct G {
    pub m: ModelProto,
}

/// A value info; a negative size is the symbol `batch`.
pub fn vi(name: &str, elem: DataType, dims: &[i64]) -> ValueInfoProto {
    let dims: Vec<Extent> = dims
        .iter()
        .map(|&d| {
            if d < 0 {
                Extent::Symbol("batch")
            } else {
                Extent::Fixed(d)
            }
        })
        .collect();
    value_info(name, elem, &dims)
}

pub use monolift_converter::onnx_build::tensor_f32 as f32_tensor;

pub fn node(op: &str, name: &str, inputs: &[&str], outputs: &[&str]) -> NodeProto {
    onnx_build::node(op, name, inputs, outputs, vec![])
}

pub fn kv(k: &str, v: &str) -> StringStringEntryProto {
    let mut e = StringStringEntryProto::new();
    e.key = k.into();
    e.value = v.into();
    e
}

pub use monolift_converter::onnx_build::attr_graph as graph_attr;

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
        self.g().input.push(vi(name, DataType::FLOAT, dims));
        self
    }
    pub fn output(mut self, name: &str, dims: &[i64]) -> G {
        self.g().output.push(vi(name, DataType::FLOAT, dims));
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
        self.g().value_info.push(vi(name, DataType::FLOAT, dims));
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
        let dom = if n.domain.is_empty() {
            String::new()
        } else {
            format!("{}::", n.domain)
        };
        s += &format!(
            "node {} = {dom}{}({}) -> {}",
            n.name,
            n.op_type,
            n.input.join(", "),
            n.output.join(", ")
        );
        if !n.metadata_props.is_empty() {
            let md: Vec<String> = n
                .metadata_props
                .iter()
                .map(|p| format!("{}={}", p.key, p.value))
                .collect();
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
    let ops: Vec<String> = m
        .opset_import
        .iter()
        .map(|o| {
            format!(
                "{}:{}",
                if o.domain.is_empty() { "ai.onnx" } else { &o.domain },
                o.version
            )
        })
        .collect();
    s += &format!("opsets: {}\n", ops.join(", "));
    let fs: Vec<String> = m
        .functions
        .iter()
        .map(|f| format!("{}::{}", f.domain, f.name))
        .collect();
    s += &format!("functions: {}\n", fs.join(", "));
    s
}
