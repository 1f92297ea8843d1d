//! Composing the RGB+Depth baseline: a depth-estimator graph, the heatmap step as graph
//! ops, and the teacher, into one model that takes only RGB.
//!
//! ```text
//! rgb u8 [B,H,h,w,3] -> [F,3,h,w] float/255 -> Resize(cubic, half_pixel) to S x S
//!   -> (x - ImageNet mean) / std -> depth_estimator/* -> relative inverse depth [F,S,S]
//!   -> Resize(linear, half_pixel) to h x w -> per-frame min-max to [0,1] (constant -> 0)
//!   -> Round(255 x) -> Gather(colormap LUT) -> depth_heatmap u8 [B,H,h,w,3] -> teacher
//! ```
//! This is `monolift_train.depth_estimator` + `depth.inverse_depth_to_heatmap` written as
//! ONNX ops; the LUT comes from the export's metadata, so the colormap is defined once.
//! [`compose_rgbd_sensor`] is the same heatmap step on metric depth from a sensor
//! (`depth.depth_to_heatmap`): rgb and depth in, no estimator.
//!
//! Invariants: every depth-estimator name is prefixed `depth_estimator/` and every glue
//! name `heatmap/`, so nothing collides with the teacher's names; the graph input
//! `depth_heatmap` disappears and a node of the same name's producer takes its place (with
//! a value_info entry so it can be inspected or stripped to); nodes stay topologically
//! sorted (glue and estimator first: they read only `rgb` and their own initializers).

use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::{AttributeProto, GraphProto, ModelProto, NodeProto, TensorProto};

use crate::contract as c;
use crate::error::{Error, Result};
use crate::inspect::declared;
use crate::onnx_build::{
    attr_float, attr_int, attr_ints, attr_str, attr_type, tensor_f32, tensor_f64, tensor_i64, tensor_u8,
};
use monolift_artifact::manifest::Dim;

pub const DEPTH_PREFIX: &str = "depth_estimator/";
const GLUE: &str = "heatmap/";
const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Builds the glue nodes; every name gets the `heatmap/` prefix.
struct Glue {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
}

impl Glue {
    fn name(s: &str) -> String {
        format!("{GLUE}{s}")
    }
    fn node(&mut self, op: &str, out: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        let mut n = NodeProto::new();
        n.op_type = op.into();
        n.name = Self::name(out);
        n.input = inputs.iter().map(|s| s.to_string()).collect();
        n.output = vec![Self::name(out)];
        n.attribute = attrs;
        self.nodes.push(n);
        Self::name(out)
    }
    /// A constant: pushed once; a second call with the same name (the steps share
    /// `zero`) returns the first.
    fn f32(&mut self, name: &str, dims: &[i64], v: &[f32]) -> String {
        if !self.has(name) {
            self.inits.push(tensor_f32(&Self::name(name), dims, v));
        }
        Self::name(name)
    }
    fn has(&self, name: &str) -> bool {
        let full = Self::name(name);
        self.inits.iter().any(|t| t.name == full)
    }
    fn i64(&mut self, name: &str, v: &[i64]) -> String {
        self.inits.push(tensor_i64(&Self::name(name), &[v.len() as i64], v));
        Self::name(name)
    }
    fn f64(&mut self, name: &str, v: f64) -> String {
        if !self.has(name) {
            self.inits.push(tensor_f64(&Self::name(name), &[], &[v]));
        }
        Self::name(name)
    }
    /// `x` [F, 1, h, w] (inverse depth, f32, or f64 when `double`) -> `colours` [F, h, w, 3]
    /// uint8: per-frame min-max to [0, 1] (a constant frame -> 0), then, in f32,
    /// Round(255 x) (half to even, like numpy) and the colormap LUT. `double` keeps the
    /// normalisation in f64, as `depth.normalise_per_frame` computes it, so the indices
    /// match the Python heatmaps exactly.
    fn heatmap(&mut self, x: &str, lut: &[[u8; 3]], double: bool) -> String {
        let unit01 = self.per_frame_unit(x, double);
        self.colours(&unit01, lut, double)
    }
    /// `inv` [F, 1, h, w] f64 inverse depth -> `colours` on the fixed range `[near, far]`
    /// metres: `(inv - 1/far) * (1 / (1/near - 1/far))` clipped to [0, 1], the constants and
    /// the ops those of `depth.range_inverse_depth`, so the levels match it exactly.
    fn range_heatmap(&mut self, inv: &str, lut: &[[u8; 3]], (near, far): (f64, f64)) -> String {
        let lo = self.f64("range_lo", 1.0 / far);
        let scale = self.f64("range_scale", 1.0 / (1.0 / near - 1.0 / far));
        let shifted = self.node("Sub", "range_shifted", &[inv, &lo], vec![]);
        let scaled = self.node("Mul", "range_scaled", &[&shifted, &scale], vec![]);
        let (zero, one) = (self.f64("zero64", 0.0), self.f64("one64", 1.0));
        let above = self.node("Max", "range_above", &[&scaled, &zero], vec![]);
        let unit01 = self.node("Min", "range_norm", &[&above, &one], vec![]);
        self.colours(&unit01, lut, true)
    }
    /// Per-frame min-max of `x` to [0, 1] (a constant frame -> 0), in `x`'s type.
    fn per_frame_unit(&mut self, x: &str, double: bool) -> String {
        let red = vec![attr_ints("axes", &[1, 2, 3]), attr_int("keepdims", 1)];
        let lo = self.node("ReduceMin", "lo", &[x], red.clone());
        let hi = self.node("ReduceMax", "hi", &[x], red);
        let span = self.node("Sub", "span", &[&hi, &lo], vec![]);
        let (nzero, none) = if double {
            (self.f64("zero64", 0.0), self.f64("one64", 1.0))
        } else {
            (self.f32("zero", &[], &[0.0]), self.f32("one", &[], &[1.0]))
        };
        let varies = self.node("Greater", "varies", &[&span, &nzero], vec![]);
        let safe = self.node("Where", "safe_span", &[&varies, &span, &none], vec![]);
        let shifted = self.node("Sub", "shifted", &[x, &lo], vec![]);
        let scaled = self.node("Div", "scaled", &[&shifted, &safe], vec![]);
        self.node("Where", "norm", &[&varies, &scaled, &nzero], vec![])
    }
    /// `unit01` [F, 1, h, w] in [0, 1] (f64 when `double`, else f32) -> [F, h, w, 3] uint8:
    /// in f32, Round(255 x) (half to even, like numpy) and the colormap LUT.
    fn colours(&mut self, unit01: &str, lut: &[[u8; 3]], double: bool) -> String {
        let mut unit01 = unit01.to_string();
        let zero = self.f32("zero", &[], &[0.0]);
        if double {
            unit01 = self.node("Cast", "norm32", &[&unit01], vec![attr_type("to", DataType::FLOAT)]);
        }
        let c255 = self.f32("c255", &[], &[255.0]);
        let x255 = self.node("Mul", "x255", &[&unit01, &c255], vec![]);
        let rounded = self.node("Round", "rounded", &[&x255], vec![]);
        let clipped = self.node("Clip", "clipped", &[&rounded, &zero, &c255], vec![]);
        let idx = self.node("Cast", "index", &[&clipped], vec![attr_type("to", DataType::INT64)]);
        let axes1 = self.i64("squeeze_axes", &[1]);
        let idx3 = self.node("Squeeze", "index3", &[&idx, &axes1], vec![]);
        let flat: Vec<u8> = lut.iter().flatten().copied().collect();
        self.inits.push(tensor_u8(&Self::name("colormap"), &[256, 3], &flat));
        self.node(
            "Gather",
            "colours",
            &[&Self::name("colormap"), &idx3],
            vec![attr_int("axis", 0)],
        )
    }
    /// `sizes` for Resize: [frames of `x`, rest...] (the frame count stays dynamic).
    fn sizes(&mut self, tag: &str, x: &str, rest: &[i64]) -> String {
        let shape = self.node("Shape", &format!("{tag}_shape"), &[x], vec![]);
        let (s0, s1) = (
            self.i64(&format!("{tag}_s0"), &[0]),
            self.i64(&format!("{tag}_s1"), &[1]),
        );
        let n = self.node("Slice", &format!("{tag}_n"), &[&shape, &s0, &s1], vec![]);
        let r = self.i64(&format!("{tag}_rest"), rest);
        self.node("Concat", &format!("{tag}_sizes"), &[&n, &r], vec![attr_int("axis", 0)])
    }
}

fn rename(s: &mut String) {
    if !s.is_empty() {
        *s = format!("{DEPTH_PREFIX}{s}");
    }
}

fn prefix_graph(g: &mut GraphProto) {
    for n in &mut g.node {
        rename(&mut n.name);
        n.input.iter_mut().for_each(rename);
        n.output.iter_mut().for_each(rename);
        for a in &mut n.attribute {
            if let Some(sub) = a.g.as_mut() {
                prefix_graph(sub);
            }
            a.graphs.iter_mut().for_each(prefix_graph);
        }
    }
    for t in &mut g.initializer {
        rename(&mut t.name);
    }
    for v in g
        .input
        .iter_mut()
        .chain(g.output.iter_mut())
        .chain(g.value_info.iter_mut())
    {
        rename(&mut v.name);
    }
}

/// The depth estimator's input side S.
pub fn estimator_side(depth: &ModelProto) -> Result<i64> {
    Ok(estimator_io(depth)?.2)
}

/// The depth estimator's input side S (its input must be [N, 3, S, S] float32).
fn estimator_io(depth: &ModelProto) -> Result<(String, String, i64)> {
    let g = depth
        .graph
        .as_ref()
        .ok_or_else(|| Error::Invalid("the depth model has no graph".into()))?;
    let inits: std::collections::HashSet<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<_> = g.input.iter().filter(|i| !inits.contains(i.name.as_str())).collect();
    if inputs.len() != 1 || g.output.len() != 1 {
        return Err(Error::Invalid(format!(
            "the depth model must have one input (an image batch) and one output (depth), has {} and {}",
            inputs.len(),
            g.output.len()
        )));
    }
    let (et, dims) =
        declared(inputs[0]).ok_or_else(|| Error::Invalid("the depth model's input is not a tensor".into()))?;
    let side = match (et, dims.as_slice()) {
        (1, [_, Dim::Fixed(3), Dim::Fixed(h), Dim::Fixed(w)]) if h == w => *h as i64,
        _ => {
            return Err(Error::Invalid(format!(
                "the depth model's input '{}' must be float32 [N, 3, S, S] with a fixed S, is type {et} {dims:?}",
                inputs[0].name
            )))
        }
    };
    Ok((inputs[0].name.clone(), g.output[0].name.clone(), side))
}

/// Compose `depth` (an estimator graph) with `teacher` (stripped to the teacher outputs,
/// still reading `depth_heatmap`). `lut` is the 256-entry colormap, `h`, `w` the frame
/// size.
pub fn compose_rgbd(teacher: &ModelProto, depth: &ModelProto, lut: &[[u8; 3]], h: i64, w: i64) -> Result<ModelProto> {
    if lut.len() != 256 {
        return Err(Error::Metadata {
            key: c::META_HEATMAP_LUT.into(),
            detail: format!("{} colormap entries, expected 256", lut.len()),
        });
    }
    let (d_in, d_out, side) = estimator_io(depth)?;
    let version = |m: &ModelProto| {
        m.opset_import
            .iter()
            .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
            .map(|o| o.version)
    };
    if version(teacher) != version(depth) {
        return Err(Error::Invalid(format!(
            "the depth model uses opset {:?}, the teacher {:?}: export the depth model at the teacher's opset",
            version(depth),
            version(teacher)
        )));
    }
    let mut dm = depth.clone();
    prefix_graph(dm.graph.as_mut().unwrap());
    let (d_in, d_out) = (format!("{DEPTH_PREFIX}{d_in}"), format!("{DEPTH_PREFIX}{d_out}"));

    let mut gl = Glue {
        nodes: vec![],
        inits: vec![],
    };
    // rgb -> normalised estimator input
    let frame_shape = gl.i64("frame_shape", &[-1, h, w, 3]);
    let frames = gl.node("Reshape", "frames", &[c::RGB, &frame_shape], vec![]);
    let f = gl.node("Cast", "float", &[&frames], vec![attr_type("to", DataType::FLOAT)]);
    let nchw = gl.node("Transpose", "nchw", &[&f], vec![attr_ints("perm", &[0, 3, 1, 2])]);
    let inv255 = gl.f32("inv255", &[], &[1.0 / 255.0]);
    let unit = gl.node("Mul", "unit", &[&nchw, &inv255], vec![]);
    let up_sizes = gl.sizes("up", &unit, &[3, side, side]);
    let up = gl.node(
        "Resize",
        "up",
        &[&unit, "", "", &up_sizes],
        vec![
            attr_str("mode", "cubic"),
            attr_str("coordinate_transformation_mode", "half_pixel"),
            attr_float("cubic_coeff_a", -0.75),
        ],
    );
    let mean = gl.f32("mean", &[1, 3, 1, 1], &IMAGENET_MEAN);
    let std = gl.f32("std", &[1, 3, 1, 1], &IMAGENET_STD);
    let centred = gl.node("Sub", "centred", &[&up, &mean], vec![]);
    let mut norm = NodeProto::new();
    norm.op_type = "Div".into();
    norm.name = Glue::name("pixel_values");
    norm.input = vec![centred, std];
    norm.output = vec![d_in.clone()];
    gl.nodes.push(norm);
    // estimator output -> heatmap
    let axes1 = gl.i64("axes1", &[1]);
    let d4 = gl.node("Unsqueeze", "depth4", &[&d_out, &axes1], vec![]);
    let down_sizes = gl.sizes("down", &d4, &[1, h, w]);
    let down = gl.node(
        "Resize",
        "down",
        &[&d4, "", "", &down_sizes],
        vec![
            attr_str("mode", "linear"),
            attr_str("coordinate_transformation_mode", "half_pixel"),
        ],
    );
    let colours = gl.heatmap(&down, lut, false);
    // Back to rgb's own shape [B, H', h, w, 3]: the same graph then serves a window (H' = H)
    // and, cut at depth_heatmap with the frame axis fixed to 1, one frame per call.
    let heat_shape = gl.node("Shape", "heat_shape", &[c::RGB], vec![]);
    let mut last = NodeProto::new();
    last.op_type = "Reshape".into();
    last.name = Glue::name("depth_heatmap");
    last.input = vec![colours, heat_shape];
    last.output = vec![c::DEPTH_HEATMAP.into()];

    // Glue up to the estimator's input, the estimator, the rest of the glue, the teacher.
    let dg = dm.graph.take().unwrap();
    let split = gl
        .nodes
        .iter()
        .position(|n| n.output == vec![d_in.clone()])
        .expect("built above")
        + 1;
    let post = gl.nodes.split_off(split);
    let nodes: Vec<NodeProto> = gl.nodes.into_iter().chain(dg.node).chain(post).chain([last]).collect();
    let inits: Vec<TensorProto> = gl.inits.into_iter().chain(dg.initializer).collect();
    feed_teacher(teacher, nodes, inits, None)
}

/// `teacher` with `nodes` (which compute `depth_heatmap`) in front of its own: the graph
/// input `depth_heatmap` goes, `extra_input` (if any) comes, and the heatmap keeps a
/// value_info entry. Nodes stay topologically sorted: `nodes` read only graph inputs and
/// their own initializers.
fn feed_teacher(
    teacher: &ModelProto,
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
    extra_input: Option<onnx_protobuf::ValueInfoProto>,
) -> Result<ModelProto> {
    let mut out = teacher.clone();
    let tg = out
        .graph
        .as_mut()
        .ok_or_else(|| Error::Invalid("the teacher model has no graph".into()))?;
    let mut heat_vi = tg
        .input
        .iter()
        .position(|i| i.name == c::DEPTH_HEATMAP)
        .map(|i| tg.input.remove(i))
        .ok_or_else(|| Error::Invalid(format!("the teacher graph has no '{}' input", c::DEPTH_HEATMAP)))?;
    let teacher_nodes = std::mem::take(&mut tg.node);
    tg.node = nodes.into_iter().chain(teacher_nodes).collect();
    tg.initializer.extend(inits);
    if let Some(vi) = extra_input {
        // Just before the instruction, so the order reads rgb, depth, instruction.
        let at = tg
            .input
            .iter()
            .position(|i| i.name == c::INSTRUCTION)
            .unwrap_or(tg.input.len());
        tg.input.insert(at, vi);
    }
    // Keep its type so the heatmap can be inspected or stripped to, but leave the batch axis
    // unnamed: a runtime that fixes the input batch must not meet a second "batch" symbol.
    if let Some(onnx_protobuf::type_proto::Value::TensorType(tt)) =
        heat_vi.type_.as_mut().and_then(|t| t.value.as_mut())
    {
        if let Some(d0) = tt.shape.as_mut().and_then(|s| s.dim.first_mut()) {
            d0.value = None;
        }
    }
    tg.value_info.push(heat_vi);
    Ok(out)
}

/// `depth.MIN_DEPTH`: metres; zero or negative sensor depth (no return) is clamped to it
/// before inversion. golden.npz's sensor samples hold such pixels, so verify checks it.
pub const MIN_DEPTH: f64 = 1e-3;

/// The RGB+Depth baseline with depth from a sensor (`--target rgbd-sensor`): metric depth
/// in, `depth.depth_to_heatmap` as graph ops, then the teacher.
///
/// ```text
/// depth f32 [B,H',h,w] metres -> [F,1,h,w] -> f64 -> Max(MIN_DEPTH) -> 1/x
///   -> per-frame min-max to [0,1] (constant -> 0)
///      or, with `range` [near, far], (x - 1/far) / (1/near - 1/far) clipped to [0,1]
///   -> f32 -> Round(255 x) -> Gather(LUT) -> depth_heatmap u8 [B,H',h,w,3] -> teacher
/// ```
/// The normalisation runs in f64 like the Python, so the heatmaps match it exactly.
pub fn compose_rgbd_sensor(
    teacher: &ModelProto,
    lut: &[[u8; 3]],
    range: Option<(f64, f64)>,
    h: i64,
    w: i64,
) -> Result<ModelProto> {
    if lut.len() != 256 {
        return Err(Error::Metadata {
            key: c::META_HEATMAP_LUT.into(),
            detail: format!("{} colormap entries, expected 256", lut.len()),
        });
    }
    let tg = teacher
        .graph
        .as_ref()
        .ok_or_else(|| Error::Invalid("the teacher model has no graph".into()))?;
    let rgb_vi = tg
        .input
        .iter()
        .find(|i| i.name == c::RGB)
        .ok_or_else(|| Error::Invalid(format!("the teacher graph has no '{}' input", c::RGB)))?;
    // depth: rgb's [B, H, h, w] without the channel axis, float32.
    let mut depth_vi = rgb_vi.clone();
    depth_vi.name = c::SENSOR_DEPTH.into();
    match depth_vi.type_.as_mut().and_then(|t| t.value.as_mut()) {
        Some(onnx_protobuf::type_proto::Value::TensorType(tt)) => {
            tt.elem_type = DataType::FLOAT as i32;
            if let Some(shape) = tt.shape.as_mut() {
                shape.dim.truncate(4);
            }
        }
        _ => {
            return Err(Error::Invalid(format!(
                "the teacher's '{}' input is not a tensor",
                c::RGB
            )))
        }
    }
    let mut gl = Glue {
        nodes: vec![],
        inits: vec![],
    };
    let frame_shape = gl.i64("sensor_frame_shape", &[-1, 1, h, w]);
    let frames = gl.node("Reshape", "sensor_frames", &[c::SENSOR_DEPTH, &frame_shape], vec![]);
    let d64 = gl.node(
        "Cast",
        "sensor_f64",
        &[&frames],
        vec![attr_type("to", DataType::DOUBLE)],
    );
    let min_depth = gl.f64("min_depth", MIN_DEPTH);
    let clamped = gl.node("Max", "clamped", &[&d64, &min_depth], vec![]);
    let one = gl.f64("numerator", 1.0);
    let inv = gl.node("Div", "inverse", &[&one, &clamped], vec![]);
    let colours = match range {
        Some(r) => gl.range_heatmap(&inv, lut, r),
        None => gl.heatmap(&inv, lut, true),
    };
    // [F, h, w, 3] -> depth's own shape + [3]: a window, or one frame once the frame axis
    // is fixed to 1.
    let dshape = gl.node("Shape", "sensor_shape", &[c::SENSOR_DEPTH], vec![]);
    let three = gl.i64("channels", &[3]);
    let heat_shape = gl.node("Concat", "heat_shape", &[&dshape, &three], vec![attr_int("axis", 0)]);
    let mut last = NodeProto::new();
    last.op_type = "Reshape".into();
    last.name = Glue::name("depth_heatmap");
    last.input = vec![colours, heat_shape];
    last.output = vec![c::DEPTH_HEATMAP.into()];
    gl.nodes.push(last);
    feed_teacher(teacher, gl.nodes, gl.inits, Some(depth_vi))
}

/// The fixed heatmap range `[near, far]` metres from the export's metadata
/// (`data.heatmap_range`); `None` when it is `[]` or absent (an export from before the key):
/// per-frame min-max.
pub fn range_from_metadata(m: &ModelProto) -> Result<Option<(f64, f64)>> {
    let Some(p) = m.metadata_props.iter().find(|p| p.key == c::META_HEATMAP_RANGE) else {
        return Ok(None);
    };
    let bad = |detail: String| Error::Metadata {
        key: c::META_HEATMAP_RANGE.into(),
        detail,
    };
    let v: Vec<f64> = serde_json::from_str(&p.value).map_err(|e| bad(e.to_string()))?;
    match v[..] {
        [] => Ok(None),
        [near, far] if near > 0.0 && near < far && far.is_finite() => Ok(Some((near, far))),
        _ => Err(bad(format!(
            "{v:?}: expected [] or [near, far] metres with 0 < near < far"
        ))),
    }
}

/// The LUT from the export's metadata.
pub fn lut_from_metadata(m: &ModelProto) -> Result<Vec<[u8; 3]>> {
    let v = m
        .metadata_props
        .iter()
        .find(|p| p.key == c::META_HEATMAP_LUT)
        .ok_or_else(|| Error::Metadata {
            key: c::META_HEATMAP_LUT.into(),
            detail: "missing (re-export with this version of monolift_train)".into(),
        })?;
    serde_json::from_str(&v.value).map_err(|e| Error::Metadata {
        key: c::META_HEATMAP_LUT.into(),
        detail: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use onnx_protobuf::StringStringEntryProto;

    fn with_range(value: Option<&str>) -> ModelProto {
        let mut m = ModelProto::new();
        if let Some(v) = value {
            let mut p = StringStringEntryProto::new();
            p.key = c::META_HEATMAP_RANGE.into();
            p.value = v.into();
            m.metadata_props.push(p);
        }
        m
    }

    #[test]
    fn the_heatmap_range_metadata_is_read_and_checked() {
        assert_eq!(range_from_metadata(&with_range(None)).unwrap(), None);
        assert_eq!(range_from_metadata(&with_range(Some("[]"))).unwrap(), None);
        assert_eq!(
            range_from_metadata(&with_range(Some("[0.4, 1.6]"))).unwrap(),
            Some((0.4, 1.6))
        );
        for bad in ["[1.6, 0.4]", "[0, 1]", "[0.5]", "[0.5, 1, 2]", "\"near\""] {
            let e = range_from_metadata(&with_range(Some(bad))).unwrap_err().to_string();
            assert!(e.contains(c::META_HEATMAP_RANGE), "{bad}: {e}");
        }
    }
}
