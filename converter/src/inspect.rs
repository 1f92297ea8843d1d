//! `inspect`: the report a user reads first — interface, ops, parameters, opsets,
//! metadata, and for every output the graph inputs it depends on.

use std::collections::BTreeMap;

use onnx_protobuf::{ModelProto, TensorProto, ValueInfoProto};
use serde::Serialize;

use crate::error::{Error, Result};
use crate::graph::GraphIndex;
use crate::validate::dtype_name;
use monolift_artifact::manifest::Dim;

#[derive(Debug, Serialize)]
pub struct IoInfo {
    pub name: String,
    pub dtype: String,
    /// fixed sizes as numbers, symbolic ones as their names, unknown as "?"
    pub shape: Vec<serde_json::Value>,
}

#[derive(Debug, Serialize)]
pub struct Parameters {
    /// elements stored in graph initializers
    pub initializer_elements: u64,
    pub initializer_tensors: usize,
    /// elements stored in Constant nodes' `value` tensors
    pub constant_elements: u64,
    pub constant_tensors: usize,
    /// initializer_elements + constant_elements
    pub total: u64,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub ir_version: i64,
    pub producer: String,
    pub opsets: BTreeMap<String, i64>,
    pub inputs: Vec<IoInfo>,
    pub outputs: Vec<IoInfo>,
    pub nodes: usize,
    pub ops: BTreeMap<String, usize>,
    pub parameters: Parameters,
    pub functions: usize,
    pub metadata: BTreeMap<String, String>,
    /// output -> the graph inputs (not initializers) it depends on
    pub depends_on: BTreeMap<String, Vec<String>>,
}

/// Elements of a tensor (0 for malformed dims; `validate` reports those).
pub fn tensor_elements(t: &TensorProto) -> u64 {
    t.dims
        .iter()
        .try_fold(1u64, |a, &d| if d < 0 { None } else { a.checked_mul(d as u64) })
        .unwrap_or(0)
}

/// A value's declared tensor type: element type and dims (an unknown dim is
/// `Dim::Symbol("?")`, no shape at all is an empty list). `None` for a non-tensor or
/// missing type.
pub use monolift_artifact::declared::declared;

pub fn io_info(v: &ValueInfoProto) -> IoInfo {
    let (dtype, shape) = match declared(v) {
        Some((et, dims)) => (
            dtype_name(et).to_string(),
            dims.into_iter()
                .map(|d| match d {
                    Dim::Fixed(n) => serde_json::json!(n),
                    Dim::Symbol(s) => serde_json::json!(s),
                })
                .collect(),
        ),
        None if v.type_.is_some() => ("non-tensor".to_string(), vec![]),
        None => ("?".to_string(), vec![]),
    };
    IoInfo {
        name: v.name.clone(),
        dtype,
        shape,
    }
}

pub fn parameters(m: &ModelProto) -> Parameters {
    let g = m.graph.as_ref();
    let inits = g.map(|g| g.initializer.as_slice()).unwrap_or(&[]);
    let const_nodes: Vec<&onnx_protobuf::NodeProto> = g
        .map(|g| g.node.iter().filter(|n| n.op_type == "Constant").collect())
        .unwrap_or_default();
    let consts: Vec<&TensorProto> = const_nodes
        .iter()
        .flat_map(|n| n.attribute.iter().filter_map(|a| a.t.as_ref()))
        .collect();
    // Scalar and list forms of Constant (value_float, value_ints, ...) count too.
    let scalar_elements: u64 = const_nodes
        .iter()
        .flat_map(|n| n.attribute.iter())
        .map(|a| match a.name.as_str() {
            "value_float" | "value_int" => 1,
            "value_floats" => a.floats.len() as u64,
            "value_ints" => a.ints.len() as u64,
            _ => 0,
        })
        .sum();
    let initializer_elements = inits.iter().map(tensor_elements).sum();
    let constant_elements = consts.iter().map(|t| tensor_elements(t)).sum::<u64>() + scalar_elements;
    Parameters {
        initializer_elements,
        initializer_tensors: inits.len(),
        constant_elements,
        constant_tensors: consts.len(),
        total: initializer_elements + constant_elements,
    }
}

pub fn inspect(m: &ModelProto) -> Result<Report> {
    let g = m
        .graph
        .as_ref()
        .ok_or_else(|| Error::Invalid("the model has no graph".into()))?;
    let idx = GraphIndex::new(g)?;
    let mut ops = BTreeMap::new();
    for n in &g.node {
        let key = if n.domain.is_empty() {
            n.op_type.clone()
        } else {
            format!("{}::{}", n.domain, n.op_type)
        };
        *ops.entry(key).or_insert(0) += 1;
    }
    let mut depends_on = BTreeMap::new();
    for o in &g.output {
        let (_, sources) = idx.ancestors(&[o.name.as_str()]);
        let deps: Vec<String> = g
            .input
            .iter()
            .filter(|i| sources.contains(&i.name))
            .map(|i| i.name.clone())
            .collect();
        depends_on.insert(o.name.clone(), deps);
    }
    Ok(Report {
        ir_version: m.ir_version,
        producer: format!("{} {}", m.producer_name, m.producer_version).trim().to_string(),
        opsets: m
            .opset_import
            .iter()
            .map(|o| {
                (
                    if o.domain.is_empty() {
                        "ai.onnx".into()
                    } else {
                        o.domain.clone()
                    },
                    o.version,
                )
            })
            .collect(),
        inputs: g
            .input
            .iter()
            .filter(|i| !idx.initializers.contains(i.name.as_str()))
            .map(io_info)
            .collect(),
        outputs: g.output.iter().map(io_info).collect(),
        nodes: g.node.len(),
        ops,
        parameters: parameters(m),
        functions: m.functions.len(),
        metadata: m
            .metadata_props
            .iter()
            .map(|p| (p.key.clone(), p.value.clone()))
            .collect(),
        depends_on,
    })
}

fn shape_str(s: &[serde_json::Value]) -> String {
    let parts: Vec<String> = s
        .iter()
        .map(|d| d.as_str().map(str::to_string).unwrap_or_else(|| d.to_string()))
        .collect();
    format!("[{}]", parts.join(", "))
}

/// Human-readable rendering; long metadata values are shortened.
pub fn render_text(r: &Report) -> String {
    let mut s = String::new();
    let w = |s: &mut String, line: String| {
        s.push_str(&line);
        s.push('\n');
    };
    w(
        &mut s,
        format!(
            "ir_version {}  producer {}  opsets {:?}",
            r.ir_version, r.producer, r.opsets
        ),
    );
    w(&mut s, "inputs:".into());
    for i in &r.inputs {
        w(
            &mut s,
            format!("  {:<28} {:<8} {}", i.name, i.dtype, shape_str(&i.shape)),
        );
    }
    w(&mut s, "outputs (and the graph inputs each depends on):".into());
    for o in &r.outputs {
        let deps = r.depends_on.get(&o.name).map(|d| d.join(", ")).unwrap_or_default();
        w(
            &mut s,
            format!(
                "  {:<28} {:<8} {:<22} <- {}",
                o.name,
                o.dtype,
                shape_str(&o.shape),
                deps
            ),
        );
    }
    let p = &r.parameters;
    w(
        &mut s,
        format!(
            "parameters: {} ({:.3}M) = {} in {} initializers + {} in {} Constant nodes",
            p.total,
            p.total as f64 / 1e6,
            p.initializer_elements,
            p.initializer_tensors,
            p.constant_elements,
            p.constant_tensors
        ),
    );
    w(&mut s, format!("nodes: {}  local functions: {}", r.nodes, r.functions));
    let ops: Vec<String> = r.ops.iter().map(|(k, v)| format!("{k} {v}")).collect();
    w(&mut s, format!("ops: {}", ops.join(", ")));
    if !r.metadata.is_empty() {
        w(&mut s, "metadata:".into());
        for (k, v) in &r.metadata {
            let v = if v.chars().count() > 80 {
                format!("{}… ({} chars)", v.chars().take(77).collect::<String>(), v.len())
            } else {
                v.clone()
            };
            w(&mut s, format!("  {k} = {v}"));
        }
    }
    s
}
