//! `manifest.json`: what an edge artifact promises (DESIGN.md, "What the edge artifact
//! promises"). monolift-compile writes it, monolift-run reads it; this struct is the one
//! definition both use, so every field name exists once on the Rust side.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::tensor::DType;

/// The manifest format this build reads and writes. Bump on any incompatible change.
pub const FORMAT_VERSION: u32 = 1;
pub const MANIFEST_FILE: &str = "manifest.json";

/// One axis of a tensor: a fixed size or a named symbolic size (e.g. "batch").
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Dim {
    Fixed(u64),
    Symbol(String),
}

impl Dim {
    /// The size with every symbol bound to `symbol_value`.
    pub fn resolve(&self, symbol_value: usize) -> usize {
        match self {
            Dim::Fixed(n) => *n as usize,
            Dim::Symbol(_) => symbol_value,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<Dim>,
}

/// One ONNX file of the artifact with its interface.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelSpec {
    pub file: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
    /// Parameters: initializer elements plus Constant-node tensor elements.
    pub parameters: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Models {
    /// Full-window policy: H frames (+ depth for the rgbd target) + instruction -> action.
    pub full: ModelSpec,
    /// Per-frame encoder of the streaming pair (student target only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder: Option<ModelSpec>,
    /// Temporal head of the streaming pair: H encoder outputs + instruction -> action.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal: Option<ModelSpec>,
    /// RGB+Depth streaming, per new frame: rgb [B, 1, h, w, 3] -> depth_heatmap
    /// [B, 1, h, w, 3] (depth estimator + heatmap ops; rgbd target), or the sensor's
    /// depth [B, 1, h, w] -> depth_heatmap (heatmap ops; rgbd-sensor target).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<ModelSpec>,
    /// RGB+Depth streaming: the fused teacher on the window, rgb + depth_heatmap +
    /// instruction -> action (rgbd and rgbd-sensor targets).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher: Option<ModelSpec>,
}

impl Models {
    /// Every model file's spec, with its role.
    pub fn all(&self) -> Vec<(&'static str, &ModelSpec)> {
        let mut v = vec![("full", &self.full)];
        for (role, m) in [
            ("encoder", &self.encoder),
            ("temporal", &self.temporal),
            ("depth", &self.depth),
            ("teacher", &self.teacher),
        ] {
            if let Some(m) = m {
                v.push((role, m));
            }
        }
        v
    }
}

/// Graph tensor names, as the joint export named them (read from its metadata).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TensorNames {
    pub rgb: String,
    pub instruction: String,
    pub action_mean: String,
    pub action_std: String,
    /// Encoder boundary (streaming only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub boundary: Option<String>,
    /// The heatmap between depth.onnx and teacher.onnx (rgbd streaming only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_heatmap: Option<String>,
    /// The sensor's metric depth, float32 [B, H, h, w] metres (`rgbd-sensor` only): an
    /// input of rgbd.onnx and depth.onnx, so every frame must come with depth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageSpec {
    pub height: u32,
    pub width: u32,
    /// Always 3: RGB, uint8, channels last. Normalisation is inside the graph.
    pub channels: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionSpec {
    pub dim: usize,
    /// The graph predicts normalised actions x; the controller gets x * std + mean.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// Bounds in the controller's units; every emitted action is clamped to them.
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub sha256: String,
    pub bytes: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub config_sha256: String,
    pub git_commit: String,
    pub train_step: u64,
    pub variant: String,
    /// sha256 of the joint ONNX graph the artifact was compiled from.
    pub source_sha256: String,
    pub compiler: String,
}

/// The depth estimator inside an rgbd artifact (from the estimator export's metadata).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthEstimator {
    /// vits | vitb | vitl, or empty when exported from a weights directory.
    pub variant: String,
    /// "random (seed N)" or the local weights directory it was exported from.
    pub weights: String,
    /// Square input side S (518 for Depth Anything V2).
    pub input_size: u32,
    /// Parameters of the estimator graph alone (what inference reads).
    pub parameters: u64,
    /// The PyTorch model's count, as published (24.8M vits, 97.5M vitb, 335.3M vitl); a
    /// little above `parameters`: weights inference never reads are not exported.
    #[serde(default)]
    pub architecture_parameters: Option<u64>,
}

/// Where the training data came from, for a dataset imported from another format
/// (`import-lerobot`): what `data.attrs["source"]` of the training file recorded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSource {
    /// `lerobot`
    pub source: String,
    /// The dataset's name (its `repo_id`, else its directory name).
    pub dataset: String,
    /// The format version it was read in (`v3.0`, `v2.1`).
    pub codebase_version: String,
    pub fps: f64,
    /// The camera feature the policy sees (`observation.images.front`).
    pub camera_key: String,
    #[serde(default)]
    pub action_key: String,
    #[serde(default)]
    pub depth_key: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    /// `student` (RGB only, MonoLift), `rgbd` (RGB + depth estimator + fused teacher) or
    /// `rgbd-sensor` (RGB + a sensor's metric depth + fused teacher).
    pub target: String,
    pub models: Models,
    pub tensors: TensorNames,
    pub image: ImageSpec,
    /// H, frames in the observation window.
    pub history: usize,
    /// How the window is filled before H frames exist (`repeat-first`).
    pub history_padding: String,
    pub action: ActionSpec,
    pub control_rate_hz: f64,
    /// Instruction text -> its 384-d MiniLM-L6 embedding: no language model at the edge.
    pub instructions: BTreeMap<String, Vec<f32>>,
    pub instruction_dim: usize,
    /// sha256 and size of every other file of the artifact.
    pub files: BTreeMap<String, FileEntry>,
    pub provenance: Provenance,
    /// rgbd target only: which depth estimator runs inside.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_estimator: Option<DepthEstimator>,
    /// An imported dataset's origin (name, version, fps, camera key); absent for Meta-World.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<DatasetSource>,
    /// sha256 of this manifest's own JSON (compact, this struct's field order) written with
    /// this field empty: the bounds, statistics and table are checked like the files.
    #[serde(default)]
    pub manifest_sha256: String,
}

impl Manifest {
    /// The embedding of `text`, or an error listing the instructions the artifact knows.
    pub fn instruction(&self, text: &str) -> Result<&[f32], String> {
        self.instructions.get(text).map(|v| v.as_slice()).ok_or_else(|| {
            let known: Vec<_> = self.instructions.keys().map(|k| format!("{k:?}")).collect();
            if known.is_empty() {
                format!("unknown instruction {text:?}: this artifact has no instruction table")
            } else {
                format!("unknown instruction {text:?}; available: {}", known.join(", "))
            }
        })
    }

    /// The self-hash: sha256 of the compact JSON of a copy with `manifest_sha256` empty.
    pub fn content_hash(&self) -> String {
        let mut m = self.clone();
        m.manifest_sha256.clear();
        crate::artifact::sha256_bytes(&serde_json::to_vec(&m).expect("a manifest always serialises"))
    }

    /// Set `manifest_sha256` (call last, before writing).
    pub fn seal(&mut self) {
        self.manifest_sha256 = self.content_hash();
    }
}
