//! Inference backends behind one trait. `tract` (pure Rust, default) is always built;
//! `ort` (onnxruntime, loaded at run time from `ORT_DYLIB_PATH`) with the cargo feature
//! `ort`.

use std::collections::HashMap;
use std::path::Path;

use crate::tensor::Tensor;
use monolift_artifact::manifest::{Dim, ModelSpec};

#[cfg(feature = "ort")]
pub mod ort;
#[cfg(feature = "tract")]
pub mod tract;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("{path}: {backend} could not load the model: {detail}")]
    Load {
        backend: &'static str,
        path: String,
        detail: String,
    },
    #[error("{backend}: inference failed: {detail}")]
    Run { backend: &'static str, detail: String },
    #[error("backend '{0}' is not in this build (rebuild monolift-runtime with `--features {0}`)")]
    NotBuilt(&'static str),
    #[error("{0}")]
    Shape(String),
}

/// One loaded model. `run` takes the inputs in the order of the model's `ModelSpec`
/// and returns its outputs in the spec's order.
pub trait Backend: Send {
    fn name(&self) -> &'static str;
    fn run(&mut self, inputs: Vec<Tensor>) -> Result<Vec<Tensor>, BackendError>;
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendKind {
    /// tract-onnx: pure Rust, no native library.
    Tract,
    /// onnxruntime through the `ort` crate, from ORT_DYLIB_PATH (cargo feature `ort`).
    Ort,
}

impl BackendKind {
    /// The name `--backend` and an artifact's per-backend graphs use.
    pub fn as_str(self) -> &'static str {
        match self {
            BackendKind::Tract => "tract",
            BackendKind::Ort => "ort",
        }
    }
}

/// Whether this build has the backend `kind` (its cargo feature).
pub fn built(kind: BackendKind) -> bool {
    match kind {
        BackendKind::Tract => cfg!(feature = "tract"),
        BackendKind::Ort => cfg!(feature = "ort"),
    }
}

/// Whether this CPU has int8 dot-product instructions (AVX-512-VNNI, AVX-VNNI, AMX-INT8;
/// aarch64: the dot-product extension), read from `/proc/cpuinfo` (Linux).
pub fn int8_dot_product() -> bool {
    let Ok(text) = std::fs::read_to_string("/proc/cpuinfo") else {
        return false;
    };
    text.lines()
        .filter(|l| l.starts_with("flags") || l.starts_with("Features"))
        .flat_map(|l| l.split_whitespace())
        .any(|f| matches!(f, "avx512_vnni" | "avx_vnni" | "amx_int8" | "asimddp"))
}

/// A warning for a low-precision artifact on a backend and CPU where it was measured slower
/// than float32, or `None`.
pub fn precision_warning(kind: BackendKind, precision: monolift_artifact::Precision) -> Option<String> {
    let int8 = precision == monolift_artifact::Precision::Int8;
    (kind == BackendKind::Tract && int8 && !int8_dot_product()).then(|| {
        format!(
            "warning: tract runs {precision} without int8 dot-product instructions on this CPU (no AVX-512-VNNI, \
             AVX-VNNI, AMX-INT8 or aarch64 dot product): on an AVX2 CPU (Zen 3) its int8 step measured 27-45x slower \
             than float32 (README); --backend ort, or the float32 artifact, is faster here"
        )
    })
}

/// Whether the tract backend can run a bf16 artifact here (bf16 products in our kernels: a
/// build with tract, the kernels on, AVX-512F and AVX-512-BF16), or why not.
pub fn bf16_products() -> Result<(), String> {
    #[cfg(feature = "tract")]
    {
        if crate::ops::enabled().is_none() {
            return Err(
                "a bf16 artifact runs on our tract kernels, which are off here (no AVX-512F, or \
                 MONOLIFT_TRACT_KERNELS=tract)"
                    .into(),
            );
        }
        if crate::ops::Avx512Bf16::detect().is_none() {
            return Err(
                "a bf16 artifact needs AVX-512-BF16 (VDPBF16PS), which this CPU lacks; run the \
                 float32 artifact it was made from"
                    .into(),
            );
        }
        Ok(())
    }
    #[cfg(not(feature = "tract"))]
    {
        Err("a bf16 artifact runs on the tract backend, which this build leaves out".into())
    }
}

#[derive(Clone, Debug)]
pub struct BackendOptions {
    /// Intra-op threads; 1 = single-threaded.
    pub threads: usize,
    /// tract: run the convolutions and large products with bf16 products (a bf16 artifact;
    /// the load fails where [`bf16_products`] does).
    pub bf16_products: bool,
}

impl BackendOptions {
    /// The defaults on `threads` intra-op threads.
    pub fn with_threads(threads: usize) -> BackendOptions {
        BackendOptions {
            threads,
            ..Default::default()
        }
    }
}

impl Default for BackendOptions {
    fn default() -> Self {
        BackendOptions {
            threads: 1,
            bf16_products: false,
        }
    }
}

/// Concrete shape of a spec with its symbols bound (e.g. batch = 1, frames = H).
pub fn concrete_shape(dims: &[Dim], symbols: &HashMap<String, usize>) -> Result<Vec<usize>, BackendError> {
    dims.iter()
        .map(|d| match d {
            Dim::Fixed(n) => Ok(*n as usize),
            Dim::Symbol(s) => symbols
                .get(s)
                .copied()
                .ok_or_else(|| BackendError::Shape(format!("no value for the symbolic dimension '{s}'"))),
        })
        .collect()
}

/// Where each of `names` sits among `spec`'s inputs (for graphs with several inputs, e.g.
/// the rgbd teacher's rgb, depth_heatmap, instruction); every input must be named once.
pub fn input_slots(spec: &ModelSpec, names: &[&str]) -> Result<Vec<usize>, BackendError> {
    if names.len() != spec.inputs.len() {
        return Err(BackendError::Shape(format!(
            "{}: {} tensors named, the model takes {}",
            spec.file,
            names.len(),
            spec.inputs.len()
        )));
    }
    names
        .iter()
        .map(|n| {
            spec.inputs
                .iter()
                .position(|i| i.name == *n)
                .ok_or_else(|| BackendError::Shape(format!("{}: the model has no input '{n}'", spec.file)))
        })
        .collect()
}

/// Where each of `names` sits among `spec`'s outputs (a backend returns them in that order).
pub fn output_slots(spec: &ModelSpec, names: &[&str]) -> Result<Vec<usize>, BackendError> {
    names
        .iter()
        .map(|n| {
            spec.outputs.iter().position(|o| o.name == *n).ok_or_else(|| {
                let have: Vec<&str> = spec.outputs.iter().map(|o| o.name.as_str()).collect();
                BackendError::Shape(format!(
                    "{}: the model has no output '{n}' (outputs: {have:?})",
                    spec.file
                ))
            })
        })
        .collect()
}

/// `tensors` (in the order of the names `slots` was made from) in the model's input order.
pub fn in_slots(slots: &[usize], tensors: Vec<Tensor>) -> Vec<Tensor> {
    let mut out: Vec<Option<Tensor>> = (0..slots.len()).map(|_| None).collect();
    for (&at, t) in slots.iter().zip(tensors) {
        out[at] = Some(t);
    }
    out.into_iter()
        .map(|t| t.expect("input_slots names every input once"))
        .collect()
}

/// Order named tensors as `spec`'s inputs.
pub fn by_name(spec: &ModelSpec, named: Vec<(&str, Tensor)>) -> Result<Vec<Tensor>, BackendError> {
    let names: Vec<&str> = named.iter().map(|(n, _)| *n).collect();
    let slots = input_slots(spec, &names)?;
    Ok(in_slots(&slots, named.into_iter().map(|(_, t)| t).collect()))
}

/// Load `path` (described by `spec`) with the chosen backend, with `symbols` fixing
/// every symbolic input dimension so the backend can plan for one shape.
pub fn load(
    kind: BackendKind,
    path: &Path,
    spec: &ModelSpec,
    symbols: &HashMap<String, usize>,
    opts: &BackendOptions,
) -> Result<Box<dyn Backend>, BackendError> {
    #[cfg(not(all(feature = "tract", feature = "ort")))]
    let _ = (path, spec, symbols, opts);
    match kind {
        #[cfg(feature = "tract")]
        BackendKind::Tract => Ok(Box::new(tract::TractBackend::load(path, spec, symbols, opts)?)),
        #[cfg(not(feature = "tract"))]
        BackendKind::Tract => Err(BackendError::NotBuilt("tract")),
        #[cfg(feature = "ort")]
        BackendKind::Ort => Ok(Box::new(ort::OrtBackend::load(path, spec, symbols, opts)?)),
        #[cfg(not(feature = "ort"))]
        BackendKind::Ort => Err(BackendError::NotBuilt("ort")),
    }
}
