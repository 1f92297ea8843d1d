//! Cutting the student at the encoder boundary for streaming.
//!
//! `encoder`: everything upstream of the boundary tensor, with the frame axis of its
//! inputs fixed to 1, so one call encodes one new frame. `temporal`: the boundary becomes
//! a graph input and everything downstream of it is kept.
//!
//! Invariants: (1) the encoder's only outputs are the boundary; (2) the temporal graph
//! reads none of the encoder's inputs: the boundary is the only path from them to the
//! outputs (else the graph is not separable there and the pass fails); (3) running the
//! encoder on every frame and the temporal graph on their concatenation computes exactly
//! what the full graph computes (checked numerically by `verify`).

use onnx_protobuf::ModelProto;
use serde::Serialize;

use super::shapes::{drop_value_info, fix_input_dim};
use super::strip::{strip, StripReport};
use crate::error::{Error, Result};
use crate::graph::GraphIndex;

#[derive(Debug, Serialize)]
pub struct SplitReport {
    pub boundary: String,
    pub encoder_inputs: Vec<String>,
    pub encoder_nodes: usize,
    pub temporal_inputs: Vec<String>,
    pub temporal_nodes: usize,
}

/// Split `student` (a model computing `outputs`) at `boundary`. `frame_axis` is the axis
/// of the encoder inputs that holds frames (1 for [B, H, h, w, 3]); it is fixed to 1.
pub fn split(
    student: &ModelProto,
    boundary: &str,
    outputs: &[String],
    frame_axis: usize,
) -> Result<(ModelProto, ModelProto, SplitReport)> {
    let err = |detail: String| Error::Split {
        boundary: boundary.to_string(),
        detail,
    };
    let g = student
        .graph
        .as_ref()
        .ok_or_else(|| Error::Invalid("the model has no graph".into()))?;
    let idx = GraphIndex::new(g)?;
    if !idx.producer.contains_key(boundary) {
        return Err(err("no node produces it".into()));
    }
    let boundary_vi = g
        .output
        .iter()
        .chain(g.value_info.iter())
        .find(|v| v.name == boundary)
        .cloned()
        .ok_or_else(|| err("it has no type information (make it a graph output in the export)".into()))?;

    // Encoder: what the boundary needs.
    let mut encoder = student.clone();
    let _: StripReport = strip(&mut encoder, &[boundary.to_string()])?;
    drop_value_info(&mut encoder);
    let enc_inputs: Vec<String> = encoder.graph.input.iter().map(|v| v.name.clone()).collect();
    for name in &enc_inputs {
        fix_input_dim(&mut encoder, name, frame_axis, 1)?;
    }

    // Temporal: the boundary as an input, then what the outputs need.
    let mut temporal = student.clone();
    {
        let tg = temporal.graph.as_mut().expect("has a graph");
        let producer = tg
            .node
            .iter()
            .position(|n| n.output.iter().any(|o| o == boundary))
            .expect("checked above");
        // The producer's output becomes a graph input: detach it from the node (which the
        // strip below then removes as dead, unless something else needs its other outputs).
        for o in tg.node[producer].output.iter_mut() {
            if o == boundary {
                o.clear();
            }
        }
        tg.output.retain(|o| o.name != boundary);
        tg.value_info.retain(|v| v.name != boundary);
        tg.input.insert(0, boundary_vi);
    }
    strip(&mut temporal, outputs)?;
    let temporal_inputs: Vec<String> = temporal.graph.input.iter().map(|v| v.name.clone()).collect();
    if let Some(leak) = temporal_inputs.iter().find(|n| enc_inputs.contains(n)) {
        return Err(err(format!(
            "the outputs still read '{leak}' other than through the boundary; the graph is not separable there"
        )));
    }
    let rep = SplitReport {
        boundary: boundary.to_string(),
        encoder_inputs: enc_inputs,
        encoder_nodes: encoder.graph.node.len(),
        temporal_inputs,
        temporal_nodes: temporal.graph.node.len(),
    };
    Ok((encoder, temporal, rep))
}
