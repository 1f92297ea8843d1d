//! Dead-code elimination towards a chosen set of outputs.
//!
//! Invariant after the pass: every remaining node is an ancestor of a kept output; every
//! remaining graph input, initializer, value_info entry and quantization annotation is
//! read by a remaining node or is a kept output; every remaining opset import names a
//! domain some remaining node (or kept function) uses, plus the default domain; every
//! remaining model-local function is called. Kept nodes keep their order and every field
//! (name, attributes, metadata_props, overload, unknown fields): the pass only deletes.

use std::collections::{BTreeSet, HashSet};

use onnx_protobuf::{FunctionProto, ModelProto, NodeProto, ValueInfoProto};
use serde::Serialize;

use crate::error::{Error, Result};
use crate::graph::GraphIndex;
use crate::inspect::tensor_elements;

#[derive(Debug, Default, Serialize)]
pub struct StripReport {
    pub kept_nodes: usize,
    pub removed_nodes: usize,
    /// op type -> how many nodes of it went
    pub removed_ops: std::collections::BTreeMap<String, usize>,
    pub removed_initializers: usize,
    /// elements of the removed initializers and Constant nodes
    pub removed_parameters: u64,
    pub removed_inputs: Vec<String>,
    pub removed_outputs: Vec<String>,
    pub removed_value_info: usize,
    pub removed_opsets: Vec<String>,
    pub removed_functions: Vec<String>,
}

fn function_key(domain: &str, name: &str) -> (String, String) {
    (domain.to_string(), name.to_string())
}

/// Domains used by `nodes` and the local functions they call, transitively.
fn used_domains_and_functions<'a>(
    nodes: impl Iterator<Item = &'a NodeProto>,
    functions: &'a [FunctionProto],
) -> (BTreeSet<String>, HashSet<(String, String)>) {
    let mut domains = BTreeSet::new();
    let mut called = HashSet::new();
    let mut stack: Vec<&NodeProto> = nodes.collect();
    while let Some(n) = stack.pop() {
        domains.insert(n.domain.clone());
        let key = function_key(&n.domain, &n.op_type);
        if let Some(f) = functions.iter().find(|f| function_key(&f.domain, &f.name) == key) {
            if called.insert(key) {
                stack.extend(f.node.iter());
            }
        }
        for a in &n.attribute {
            for g in a.g.as_ref().into_iter().chain(a.graphs.iter()) {
                stack.extend(g.node.iter());
            }
        }
    }
    (domains, called)
}

/// Strip `m` in place to exactly what `outputs` need. `outputs` may name graph outputs or
/// any intermediate tensor with type information in `value_info`.
pub fn strip(m: &mut ModelProto, outputs: &[String]) -> Result<StripReport> {
    if outputs.is_empty() {
        return Err(Error::EmptyResult { outputs: vec![] });
    }
    let g = m
        .graph
        .as_ref()
        .ok_or_else(|| Error::Invalid("the model has no graph".into()))?;
    let idx = GraphIndex::new(g)?;
    let available = || g.output.iter().map(|o| o.name.as_str()).collect::<Vec<_>>().join(", ");
    let mut new_outputs: Vec<ValueInfoProto> = Vec::new();
    for name in outputs {
        if let Some(o) = g.output.iter().find(|o| &o.name == name) {
            new_outputs.push(o.clone());
        } else if idx.defines(name) {
            let vi = g
                .value_info
                .iter()
                .chain(g.input.iter())
                .find(|v| &v.name == name)
                .ok_or_else(|| Error::UnknownOutput {
                    name: format!("{name}' (exists, but has no type in value_info"),
                    available: available(),
                })?;
            new_outputs.push(vi.clone());
        } else {
            return Err(Error::UnknownOutput {
                name: name.clone(),
                available: available(),
            });
        }
    }
    let targets: Vec<&str> = outputs.iter().map(String::as_str).collect();
    let (keep, sources) = idx.ancestors(&targets);
    if !keep.iter().any(|&k| k) {
        return Err(Error::EmptyResult {
            outputs: outputs.to_vec(),
        });
    }

    let mut rep = StripReport::default();
    let g = m.graph.as_mut().expect("checked above");
    // Nodes.
    let nodes = std::mem::take(&mut g.node);
    for (n, k) in nodes.into_iter().zip(&keep) {
        if *k {
            g.node.push(n);
        } else {
            rep.removed_nodes += 1;
            *rep.removed_ops.entry(n.op_type.clone()).or_default() += 1;
            if n.op_type == "Constant" {
                rep.removed_parameters += n
                    .attribute
                    .iter()
                    .filter_map(|a| a.t.as_ref())
                    .map(tensor_elements)
                    .sum::<u64>();
            }
        }
    }
    rep.kept_nodes = g.node.len();
    // Everything a kept node reads, for value_info and annotations.
    let mut live: HashSet<String> = sources.clone();
    for n in &g.node {
        live.extend(n.output.iter().cloned());
    }
    live.extend(outputs.iter().cloned());
    // Graph inputs, initializers.
    let inputs = std::mem::take(&mut g.input);
    for i in inputs {
        if sources.contains(&i.name) || outputs.contains(&i.name) {
            g.input.push(i);
        } else {
            rep.removed_inputs.push(i.name);
        }
    }
    let inits = std::mem::take(&mut g.initializer);
    for t in inits {
        if sources.contains(&t.name) {
            g.initializer.push(t);
        } else {
            rep.removed_initializers += 1;
            rep.removed_parameters += tensor_elements(&t);
        }
    }
    let sparse = std::mem::take(&mut g.sparse_initializer);
    g.sparse_initializer = sparse
        .into_iter()
        .filter(|s| s.values.as_ref().map(|v| sources.contains(&v.name)).unwrap_or(false))
        .collect();
    // Outputs.
    for o in &g.output {
        if !outputs.contains(&o.name) {
            rep.removed_outputs.push(o.name.clone());
        }
    }
    g.output = new_outputs;
    // value_info and annotations of dead tensors.
    let before = g.value_info.len();
    let out_names: HashSet<&String> = outputs.iter().collect();
    g.value_info
        .retain(|v| live.contains(&v.name) && !out_names.contains(&v.name));
    rep.removed_value_info = before - g.value_info.len();
    g.quantization_annotation.retain(|q| live.contains(&q.tensor_name));

    // Opsets and functions.
    let (domains, called) = used_domains_and_functions(g.node.iter(), &m.functions);
    let functions = std::mem::take(&mut m.functions);
    for f in functions {
        if called.contains(&function_key(&f.domain, &f.name)) {
            m.functions.push(f);
        } else {
            rep.removed_functions.push(format!("{}::{}", f.domain, f.name));
        }
    }
    let opsets = std::mem::take(&mut m.opset_import);
    for o in opsets {
        let default = o.domain.is_empty() || o.domain == "ai.onnx";
        if default || domains.contains(&o.domain) {
            m.opset_import.push(o);
        } else {
            rep.removed_opsets.push(o.domain.clone());
        }
    }
    Ok(rep)
}
