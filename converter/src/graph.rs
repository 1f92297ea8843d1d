//! A read-only index over a `GraphProto`: who produces each tensor, what each node reads
//! (including names its subgraphs capture from the outer scope), and a topological order.
//! Every pass builds one of these instead of walking the protobuf by hand.

use std::collections::{HashMap, HashSet};

use onnx_protobuf::{GraphProto, NodeProto};

use crate::error::{Error, Result};

pub struct GraphIndex<'g> {
    pub graph: &'g GraphProto,
    /// tensor name -> index of the node producing it
    pub producer: HashMap<&'g str, usize>,
    /// names of graph inputs
    pub inputs: HashSet<&'g str>,
    /// names of initializers (dense and sparse)
    pub initializers: HashSet<&'g str>,
    /// per node: every tensor it reads (explicit inputs, then subgraph captures)
    pub reads: Vec<Vec<String>>,
}

fn node_label(n: &NodeProto, i: usize) -> String {
    if n.name.is_empty() {
        format!("#{i} ({})", n.op_type)
    } else {
        format!("'{}' ({})", n.name, n.op_type)
    }
}

/// Names a subgraph reads from its enclosing scope (ONNX lets If/Loop/Scan bodies
/// capture outer tensors by name).
pub fn captures(g: &GraphProto) -> Vec<String> {
    let mut local: HashSet<&str> = g.input.iter().map(|v| v.name.as_str()).collect();
    local.extend(g.initializer.iter().map(|t| t.name.as_str()));
    local.extend(
        g.sparse_initializer
            .iter()
            .filter_map(|s| s.values.as_ref())
            .map(|t| t.name.as_str()),
    );
    for n in &g.node {
        local.extend(n.output.iter().map(String::as_str));
    }
    let mut out = Vec::new();
    let mut seen = HashSet::new();
    for n in &g.node {
        for name in node_reads(n) {
            if !local.contains(name.as_str()) && seen.insert(name.clone()) {
                out.push(name);
            }
        }
    }
    for o in &g.output {
        if !local.contains(o.name.as_str()) && seen.insert(o.name.clone()) {
            out.push(o.name.clone());
        }
    }
    out
}

/// Every tensor a node reads: its non-empty inputs and its subgraphs' captures.
pub fn node_reads(n: &NodeProto) -> Vec<String> {
    let mut r: Vec<String> = n.input.iter().filter(|s| !s.is_empty()).cloned().collect();
    for a in &n.attribute {
        if let Some(g) = a.g.as_ref() {
            r.extend(captures(g));
        }
        for g in &a.graphs {
            r.extend(captures(g));
        }
    }
    r
}

impl<'g> GraphIndex<'g> {
    pub fn new(graph: &'g GraphProto) -> Result<GraphIndex<'g>> {
        let mut producer = HashMap::new();
        let inputs: HashSet<&str> = graph.input.iter().map(|v| v.name.as_str()).collect();
        let mut initializers: HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
        initializers.extend(
            graph
                .sparse_initializer
                .iter()
                .filter_map(|s| s.values.as_ref())
                .map(|t| t.name.as_str()),
        );
        for (i, n) in graph.node.iter().enumerate() {
            for o in n.output.iter().filter(|o| !o.is_empty()) {
                if let Some(prev) = producer.insert(o.as_str(), i) {
                    return Err(Error::Invalid(format!(
                        "tensor '{o}' is produced twice, by node {} and node {}",
                        node_label(&graph.node[prev], prev),
                        node_label(n, i)
                    )));
                }
                if inputs.contains(o.as_str()) || initializers.contains(o.as_str()) {
                    return Err(Error::Invalid(format!(
                        "node {} writes '{o}', which is already a graph input or initializer",
                        node_label(n, i)
                    )));
                }
            }
        }
        let reads = graph.node.iter().map(node_reads).collect();
        Ok(GraphIndex {
            graph,
            producer,
            inputs,
            initializers,
            reads,
        })
    }

    pub fn label(&self, i: usize) -> String {
        node_label(&self.graph.node[i], i)
    }

    /// Is `name` defined in this graph (input, initializer or node output)?
    pub fn defines(&self, name: &str) -> bool {
        self.inputs.contains(name) || self.initializers.contains(name) || self.producer.contains_key(name)
    }

    /// Nodes needed to compute `targets`, walking producers and stopping at graph inputs
    /// and initializers. Returns a per-node mask and the sources reached.
    pub fn ancestors(&self, targets: &[&str]) -> (Vec<bool>, HashSet<String>) {
        let mut keep = vec![false; self.graph.node.len()];
        let mut sources = HashSet::new();
        let mut stack: Vec<String> = targets.iter().map(|s| s.to_string()).collect();
        let mut seen: HashSet<String> = HashSet::new();
        while let Some(name) = stack.pop() {
            if !seen.insert(name.clone()) {
                continue;
            }
            if self.inputs.contains(name.as_str()) || self.initializers.contains(name.as_str()) {
                sources.insert(name);
                continue;
            }
            if let Some(&i) = self.producer.get(name.as_str()) {
                if !keep[i] {
                    keep[i] = true;
                    stack.extend(self.reads[i].iter().cloned());
                }
            }
        }
        (keep, sources)
    }

    /// Kahn's algorithm over the nodes; an error names a node on a cycle.
    pub fn topo_order(&self) -> Result<Vec<usize>> {
        let n = self.graph.node.len();
        let mut indeg = vec![0usize; n];
        let mut users: Vec<Vec<usize>> = vec![Vec::new(); n];
        for (i, reads) in self.reads.iter().enumerate() {
            let mut deps: Vec<usize> = reads
                .iter()
                .filter_map(|r| self.producer.get(r.as_str()).copied())
                .collect();
            deps.sort_unstable();
            deps.dedup();
            for d in deps {
                indeg[i] += 1;
                users[d].push(i);
            }
        }
        let mut ready: Vec<usize> = (0..n).filter(|&i| indeg[i] == 0).collect();
        ready.reverse();
        let mut order = Vec::with_capacity(n);
        while let Some(i) = ready.pop() {
            order.push(i);
            for &u in &users[i] {
                indeg[u] -= 1;
                if indeg[u] == 0 {
                    ready.push(u);
                }
            }
        }
        if order.len() != n {
            let on_cycle = (0..n).find(|&i| indeg[i] > 0).unwrap_or(0);
            return Err(Error::Invalid(format!(
                "the graph has a cycle through node {}",
                self.label(on_cycle)
            )));
        }
        Ok(order)
    }
}
