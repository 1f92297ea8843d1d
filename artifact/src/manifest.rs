//! `manifest.json`: what an edge artifact promises (DESIGN.md, "What the edge artifact
//! promises"). monolift-compile writes it, monolift-run reads it; this struct is the one
//! definition both use, so every field name exists once on the Rust side. A field with a
//! closed set of values is an enum here, so a value outside it is refused when the
//! manifest is parsed, naming the values allowed.

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

/// The manifest format of a float32 artifact. Bump on any incompatible change.
pub const FORMAT_VERSION: u32 = 1;
/// The format of an artifact with low-precision graphs ([`Manifest::quantization`]): a build
/// that reads only version 1 refuses it at load instead of running its float32 graphs.
pub const FORMAT_VERSION_QUANTIZED: u32 = 2;
pub const MANIFEST_FILE: &str = "manifest.json";

/// What an artifact deploys (`--target` of `monolift-compile package`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Target {
    /// The MonoLift student: RGB only.
    Student,
    /// RGB + a depth estimator in the graph + the fused teacher: RGB only in.
    Rgbd,
    /// RGB + a depth sensor's metric depth + the fused teacher (the heatmap made in the graph).
    RgbdSensor,
}

impl Target {
    pub const ALL: [Target; 3] = [Target::Student, Target::Rgbd, Target::RgbdSensor];

    /// The name the manifest and `--target` use.
    pub fn as_str(self) -> &'static str {
        match self {
            Target::Student => "student",
            Target::Rgbd => "rgbd",
            Target::RgbdSensor => "rgbd-sensor",
        }
    }
}

impl fmt::Display for Target {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How the H-frame window is filled before H frames exist (training's rule, exported in the
/// joint graph's metadata).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum HistoryPadding {
    /// The first frame stands in for the frames before it.
    RepeatFirst,
}

impl HistoryPadding {
    pub fn as_str(self) -> &'static str {
        match self {
            HistoryPadding::RepeatFirst => "repeat-first",
        }
    }

    /// Parse the name the export writes; the error lists the names this build knows.
    pub fn parse(name: &str) -> Result<HistoryPadding, String> {
        match name {
            "repeat-first" => Ok(HistoryPadding::RepeatFirst),
            _ => Err(format!(
                "history padding {name:?} is not one this build knows (repeat-first)"
            )),
        }
    }
}

impl fmt::Display for HistoryPadding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Numeric precision of the graphs an artifact runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32 everywhere (what the compiler packages).
    #[default]
    Fp32,
    /// int8 weights (per output channel) and activations (per tensor, calibrated on
    /// demonstration frames), int32 accumulation; normalisation, softmax and the head's
    /// output stay float32.
    Int8,
    /// The float32 graphs with every convolution and large product run as bf16 products
    /// (weights and inputs rounded to bfloat16, pairs of products summed in float32) by the
    /// runtime's tract kernels on a CPU with AVX-512-BF16; everything else float32.
    Bf16,
}

impl Precision {
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Int8 => "int8",
            Precision::Bf16 => "bf16",
        }
    }

    pub fn is_fp32(&self) -> bool {
        *self == Precision::Fp32
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How a low-precision graph writes its quantisation: each backend runs integer kernels
/// only for the form it fuses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GraphForm {
    /// Float Conv/MatMul between DequantizeLinear and QuantizeLinear (int8 weights and
    /// activations, S8S8): onnxruntime fuses each group into one integer kernel.
    Qdq,
    /// QLinearConv / QLinearMatMul: tract runs these in integer kernels (it lowers a QDQ
    /// convolution to a float one between the quantise and dequantise steps).
    QOperator,
    /// The float32 graphs themselves (the same files): the runtime's tract kernels run their
    /// convolutions and large products with bf16 products (a bf16 artifact).
    Bf16Products,
}

impl GraphForm {
    pub fn as_str(self) -> &'static str {
        match self {
            GraphForm::Qdq => "qdq",
            GraphForm::QOperator => "q-operator",
            GraphForm::Bf16Products => "bf16-products",
        }
    }
}

/// The integer type of a graph's quantised activations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Activations {
    /// int8, the zero point where the calibrated range puts it (S8S8 with int8 weights).
    #[default]
    S8,
    /// uint8 (U8S8): what onnxruntime's x86 integer kernels (VPMADDUBSW, VPDPBUSD) multiply.
    U8,
}

impl Activations {
    pub fn as_str(self) -> &'static str {
        match self {
            Activations::S8 => "s8",
            Activations::U8 => "u8",
        }
    }

    pub fn is_s8(&self) -> bool {
        *self == Activations::S8
    }
}

/// How activation ranges were chosen from the calibration frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum CalibrationMethod {
    /// The smallest and largest value seen.
    Minmax,
    /// The central `percentile` % of the values seen: (100 - `percentile`) / 2 % clipped at each end.
    Percentile,
    /// The range whose quantised histogram is closest (KL divergence) to the float one
    /// (2,048-bin histogram, 256 quantised bins: one per int8 level).
    Entropy,
}

impl CalibrationMethod {
    pub fn as_str(self) -> &'static str {
        match self {
            CalibrationMethod::Minmax => "minmax",
            CalibrationMethod::Percentile => "percentile",
            CalibrationMethod::Entropy => "entropy",
        }
    }
}

impl fmt::Display for CalibrationMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The demonstration frames the activation ranges were calibrated on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The dataset's file name (where it was, not a path the edge needs).
    pub file: String,
    /// sha256 of the dataset file.
    pub sha256: String,
    /// Frames the encoder saw.
    pub frames: u64,
    /// H-frame windows the temporal head and the full-window model saw.
    pub windows: u64,
    pub method: CalibrationMethod,
    /// The percentile of `percentile` calibration (e.g. 99.99).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub percentile: Option<f64>,
    /// Seed of the window draw.
    pub seed: u64,
}

/// One backend's low-precision graphs, in the form that backend fuses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LowPrecisionGraphs {
    pub form: GraphForm,
    /// Bits of the quantised weights: 8, or 7 where onnxruntime on an x86 CPU without VNNI
    /// would saturate its int16 pair sums (`quantize --ort-weight-bits`); 16 for bf16 products. Written only when
    /// not 8, so the manifests of 8-bit graphs are those of builds without the field.
    #[serde(default = "eight_bits", skip_serializing_if = "is_eight_bits")]
    pub weight_bits: u8,
    /// The activations' integer type (`quantize --ort-activations`); written only when u8, so
    /// the manifests of int8 activations are those of builds without the field.
    #[serde(default, skip_serializing_if = "Activations::is_s8")]
    pub activations: Activations,
    /// The same roles as the manifest's float32 `models`, each with the same interface.
    pub models: Models,
}

fn eight_bits() -> u8 {
    8
}

fn is_eight_bits(b: &u8) -> bool {
    *b == 8
}

/// What `verify` measured: a low-precision graph set against the float32 graphs on the
/// same backend, in the controller's units (action = x * std + mean).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QuantizationCheck {
    /// `tract` or `ort`
    pub backend: String,
    /// `streaming mean`, `streaming std`, `full window mean` or `full window std`: the
    /// action distribution's mean or std through the streaming pair or the full-window graph
    pub output: String,
    pub max_abs_diff: f32,
    pub mean_abs_diff: f32,
    /// The gate's statistic: the `Quantization::gate_quantile` quantile (nearest rank) over
    /// the check windows of each window's largest |diff| across the action dimensions.
    /// Absent in manifests written before the quantile gate (they were gated on the max).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quantile_abs_diff: Option<f32>,
    pub tolerance: f32,
}

impl QuantizationCheck {
    /// What the gate compares with `tolerance`: the quantile, or the max where the check has
    /// none.
    pub fn gated(&self) -> f32 {
        self.quantile_abs_diff.unwrap_or(self.max_abs_diff)
    }
}

/// The low-precision graphs of a quantised artifact (`monolift-compile quantize`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quantization {
    /// The frames the int8 activation ranges came from; none for bf16 (nothing is calibrated).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<Calibration>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tract: Option<LowPrecisionGraphs>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ort: Option<LowPrecisionGraphs>,
    /// The largest |diff| allowed per action dimension against the float32 graphs, for the
    /// `gate_quantile` share of the check windows.
    pub tolerance: f32,
    /// The quantile of the windows' errors that the gate compares with `tolerance` (0.95:
    /// 95% of the check windows within it; 1: every window). Absent in manifests written
    /// before the quantile gate, which gated on the max.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate_quantile: Option<f32>,
    /// The comparison the compiler made before packaging (each within `tolerance`).
    pub checks: Vec<QuantizationCheck>,
}

impl Quantization {
    /// The backends that have graphs, with them.
    pub fn backends(&self) -> Vec<(&'static str, &LowPrecisionGraphs)> {
        [("tract", &self.tract), ("ort", &self.ort)]
            .into_iter()
            .filter_map(|(name, g)| g.as_ref().map(|g| (name, g)))
            .collect()
    }

    /// The gate's statistic as it is printed: `q95` for 0.95, `max` for 1 or a manifest of
    /// the max gate (no `gate_quantile`).
    pub fn gate_label(&self) -> String {
        quantile_label(self.gate_quantile.unwrap_or(1.0))
    }
}

/// `q95` for 0.95, `q99.5` for 0.995, `max` for 1.
pub fn quantile_label(q: f32) -> String {
    if q >= 1.0 {
        "max".into()
    } else {
        let p = format!("{:.3}", q * 100.0);
        format!("q{}", p.trim_end_matches('0').trim_end_matches('.'))
    }
}

/// Element type of a model input or output.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    Float32,
    Uint8,
    Int64,
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DType::Float32 => "float32",
            DType::Uint8 => "uint8",
            DType::Int64 => "int64",
        })
    }
}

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
    pub target: Target,
    pub models: Models,
    pub tensors: TensorNames,
    pub image: ImageSpec,
    /// H, frames in the observation window.
    pub history: usize,
    /// How the window is filled before H frames exist.
    pub history_padding: HistoryPadding,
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
    /// The precision the artifact runs (`fp32` unless `monolift-compile quantize` made it).
    #[serde(default, skip_serializing_if = "Precision::is_fp32")]
    pub precision: Precision,
    /// A low-precision artifact's graphs per backend and how they were made; `models` then
    /// holds the float32 graphs they were made from and verified against.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quantization: Option<Quantization>,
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

    /// The format version this manifest needs: 2 once it has low-precision graphs.
    pub fn required_format_version(&self) -> u32 {
        if self.quantization.is_some() || !self.precision.is_fp32() {
            FORMAT_VERSION_QUANTIZED
        } else {
            FORMAT_VERSION
        }
    }

    /// Every model file's spec with its role, the low-precision graphs' too (`tract:encoder`).
    pub fn all_models(&self) -> Vec<(String, &ModelSpec)> {
        let mut v: Vec<(String, &ModelSpec)> = self.models.all().into_iter().map(|(r, m)| (r.to_string(), m)).collect();
        if let Some(q) = &self.quantization {
            for (backend, g) in q.backends() {
                v.extend(g.models.all().into_iter().map(|(r, m)| (format!("{backend}:{r}"), m)));
            }
        }
        v
    }

    /// The graphs `backend` (`tract`, `ort`) runs: the float32 ones of a float32 artifact,
    /// else that backend's low-precision ones; never the float32 ones in their place.
    pub fn models_for(&self, backend: &str) -> Result<&Models, String> {
        if self.precision.is_fp32() {
            return Ok(&self.models);
        }
        let q = self
            .quantization
            .as_ref()
            .ok_or_else(|| format!("a {} artifact without its 'quantization' graphs", self.precision))?;
        q.backends()
            .into_iter()
            .find(|(name, _)| *name == backend)
            .map(|(_, g)| &g.models)
            .ok_or_else(|| {
                if self.precision == Precision::Bf16 {
                    return format!(
                        "this artifact is bf16: only tract runs it (bf16 products in its kernels, on a CPU \
                         with AVX-512-BF16); '{backend}' has no bf16 kernels here; run it with --backend tract, \
                         or the float32 artifact it was made from on {backend}"
                    );
                }
                let have: Vec<&str> = q.backends().into_iter().map(|(n, _)| n).collect();
                format!(
                    "this artifact is {} and has no {} graphs for backend '{backend}' (it has them for: {}); \
                     quantise it for that backend (`monolift-compile quantize --backends {backend}`) or run it on one of those",
                    self.precision,
                    self.precision,
                    have.join(", ")
                )
            })
    }

    /// The self-hash: sha256 of the compact JSON of a copy with `manifest_sha256` empty.
    pub fn content_hash(&self) -> String {
        let mut m = self.clone();
        m.manifest_sha256.clear();
        crate::hash::sha256_bytes(&serde_json::to_vec(&m).expect("a manifest always serialises"))
    }

    /// Set `manifest_sha256` (call last, before writing).
    pub fn seal(&mut self) {
        self.manifest_sha256 = self.content_hash();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(file: &str) -> ModelSpec {
        ModelSpec {
            file: file.into(),
            inputs: vec![TensorSpec {
                name: "rgb".into(),
                dtype: DType::Uint8,
                shape: vec![
                    Dim::Symbol("batch".into()),
                    Dim::Fixed(3),
                    Dim::Fixed(16),
                    Dim::Fixed(16),
                    Dim::Fixed(3),
                ],
            }],
            outputs: vec![TensorSpec {
                name: "mean".into(),
                dtype: DType::Float32,
                shape: vec![Dim::Symbol("batch".into()), Dim::Fixed(4)],
            }],
            parameters: 1234,
        }
    }

    fn manifest() -> Manifest {
        Manifest {
            format_version: FORMAT_VERSION,
            target: Target::RgbdSensor,
            models: Models {
                full: spec("rgbd.onnx"),
                encoder: None,
                temporal: None,
                depth: Some(spec("depth.onnx")),
                teacher: Some(spec("teacher.onnx")),
            },
            tensors: TensorNames {
                rgb: "rgb".into(),
                instruction: "instruction".into(),
                action_mean: "mean".into(),
                action_std: "std".into(),
                boundary: None,
                depth_heatmap: Some("depth_heatmap".into()),
                depth: Some("depth".into()),
            },
            image: ImageSpec {
                height: 16,
                width: 16,
                channels: 3,
            },
            history: 3,
            history_padding: HistoryPadding::RepeatFirst,
            action: ActionSpec {
                dim: 4,
                mean: vec![0.5; 4],
                std: vec![2.0; 4],
                low: vec![-1.0; 4],
                high: vec![1.0; 4],
            },
            control_rate_hz: 20.0,
            instructions: [("open the door".to_string(), vec![0.25; 2])].into(),
            instruction_dim: 2,
            files: BTreeMap::new(),
            provenance: Provenance {
                config_sha256: "c".into(),
                git_commit: "g".into(),
                train_step: 7,
                variant: "rgbd".into(),
                source_sha256: "s".into(),
                compiler: "monolift-compile test".into(),
            },
            depth_estimator: None,
            dataset: None,
            precision: Precision::Fp32,
            quantization: None,
            manifest_sha256: String::new(),
        }
    }

    #[test]
    fn a_sealed_manifest_round_trips_and_its_self_hash_covers_every_field() {
        let mut m = manifest();
        m.seal();
        let text = serde_json::to_string(&m).unwrap();
        // the closed sets are written as the names the format documents
        for name in [
            "\"target\":\"rgbd-sensor\"",
            "\"history_padding\":\"repeat-first\"",
            "\"dtype\":\"uint8\"",
        ] {
            assert!(text.contains(name), "{name} in {text}");
        }
        let back: Manifest = serde_json::from_str(&text).unwrap();
        assert_eq!(back, m);
        assert_eq!(back.content_hash(), m.manifest_sha256);
        // the hash is of the compact JSON with the hash field empty
        let mut blank = m.clone();
        blank.manifest_sha256.clear();
        assert_eq!(
            m.manifest_sha256,
            crate::hash::sha256_bytes(serde_json::to_string(&blank).unwrap().as_bytes())
        );
        let mut edited = back.clone();
        edited.action.high[3] = 1.5;
        assert_ne!(edited.content_hash(), m.manifest_sha256);
        let mut edited = back;
        edited.target = Target::Student;
        assert_ne!(edited.content_hash(), m.manifest_sha256);
    }

    #[test]
    fn values_outside_the_closed_sets_are_refused_naming_those_allowed() {
        let text = serde_json::to_string(&manifest()).unwrap();
        let err = serde_json::from_str::<Manifest>(&text.replace("\"rgbd-sensor\"", "\"teacher\""))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("unknown variant `teacher`, expected one of `student`, `rgbd`, `rgbd-sensor`"),
            "{err}"
        );
        let err = serde_json::from_str::<Manifest>(&text.replace("\"repeat-first\"", "\"zeros\""))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("unknown variant `zeros`, expected `repeat-first`"),
            "{err}"
        );
        assert_eq!(HistoryPadding::parse("repeat-first"), Ok(HistoryPadding::RepeatFirst));
        assert!(HistoryPadding::parse("zeros").unwrap_err().contains("\"zeros\""));
        for t in Target::ALL {
            assert_eq!(serde_json::to_value(t).unwrap(), t.as_str());
        }
    }

    fn quantized(m: &Manifest) -> Manifest {
        let mut q = m.clone();
        let low = |file: &str| ModelSpec {
            file: file.into(),
            ..m.models.full.clone()
        };
        q.precision = Precision::Int8;
        q.format_version = FORMAT_VERSION_QUANTIZED;
        q.quantization = Some(Quantization {
            calibration: Some(Calibration {
                file: "demos.hdf5".into(),
                sha256: "d".into(),
                frames: 256,
                windows: 64,
                method: CalibrationMethod::Percentile,
                percentile: Some(99.99),
                seed: 0,
            }),
            tract: Some(LowPrecisionGraphs {
                form: GraphForm::QOperator,
                weight_bits: 8,
                activations: Activations::S8,
                models: Models {
                    full: low("rgbd.int8.tract.onnx"),
                    encoder: None,
                    temporal: None,
                    depth: None,
                    teacher: None,
                },
            }),
            ort: None,
            tolerance: 0.05,
            gate_quantile: None,
            checks: vec![],
        });
        q
    }

    #[test]
    fn a_float32_manifest_is_written_as_before_and_a_quantized_one_needs_version_2() {
        let m = manifest();
        let text = serde_json::to_string(&m).unwrap();
        // the new fields are absent from a float32 manifest: its bytes and self-hash are
        // those of a build without them
        assert!(!text.contains("precision") && !text.contains("quantization"), "{text}");
        assert_eq!(m.required_format_version(), FORMAT_VERSION);
        let q = quantized(&m);
        assert_eq!(q.required_format_version(), FORMAT_VERSION_QUANTIZED);
        let text = serde_json::to_string(&q).unwrap();
        for name in [
            "\"precision\":\"int8\"",
            "\"form\":\"q-operator\"",
            "\"method\":\"percentile\"",
        ] {
            assert!(text.contains(name), "{name} in {text}");
        }
        let back: Manifest = serde_json::from_str(&text).unwrap();
        assert_eq!(back, q);
        // 8-bit weights are not written (the manifests of builds before the field); 7 is
        let graphs = |q: &Manifest| q.quantization.as_ref().unwrap().tract.clone().unwrap();
        assert!(!text.contains("weight_bits"), "{text}");
        let mut seven = q.clone();
        seven.quantization.as_mut().unwrap().tract.as_mut().unwrap().weight_bits = 7;
        let text7 = serde_json::to_string(&seven).unwrap();
        assert!(text7.contains("\"weight_bits\":7"), "{text7}");
        assert_eq!(graphs(&serde_json::from_str(&text7).unwrap()).weight_bits, 7);
        assert_ne!(seven.content_hash(), q.content_hash());
        // int8 activations are not written either; uint8 ones are
        assert!(!text.contains("activations"), "{text}");
        let mut unsigned = q.clone();
        unsigned
            .quantization
            .as_mut()
            .unwrap()
            .tract
            .as_mut()
            .unwrap()
            .activations = Activations::U8;
        let text_u8 = serde_json::to_string(&unsigned).unwrap();
        assert!(text_u8.contains("\"activations\":\"u8\""), "{text_u8}");
        assert_eq!(
            graphs(&serde_json::from_str(&text_u8).unwrap()).activations,
            Activations::U8
        );
        let roles: Vec<String> = q.all_models().into_iter().map(|(r, _)| r).collect();
        assert_eq!(roles, ["full", "depth", "teacher", "tract:full"]);
        // a manifest of the max gate (before the quantile) reads and writes as it was; the
        // quantile gate records its quantile and each check's quantile, which is what it gates
        assert!(
            !text.contains("gate_quantile") && !text.contains("quantile_abs_diff"),
            "{text}"
        );
        let mut gated = q.clone();
        let check = |quantile| QuantizationCheck {
            backend: "tract".into(),
            output: "streaming mean".into(),
            max_abs_diff: 0.08,
            mean_abs_diff: 0.01,
            quantile_abs_diff: quantile,
            tolerance: 0.05,
        };
        let qz = gated.quantization.as_mut().unwrap();
        qz.gate_quantile = Some(0.95);
        qz.checks = vec![check(Some(0.03))];
        let text = serde_json::to_string(&gated).unwrap();
        assert!(
            text.contains("\"gate_quantile\":0.95") && text.contains("\"quantile_abs_diff\":0.03"),
            "{text}"
        );
        assert_eq!(serde_json::from_str::<Manifest>(&text).unwrap(), gated);
        assert_eq!((check(Some(0.03)).gated(), check(None).gated()), (0.03, 0.08));
        assert_eq!(gated.quantization.as_ref().unwrap().gate_label(), "q95");
        assert_eq!(q.quantization.as_ref().unwrap().gate_label(), "max");
        assert_eq!(
            (quantile_label(0.995), quantile_label(0.5)),
            ("q99.5".into(), "q50".into())
        );
    }

    #[test]
    fn each_backend_gets_its_own_graphs_or_a_refusal_never_the_float32_ones() {
        let m = manifest();
        assert_eq!(m.models_for("ort").unwrap(), &m.models);
        let q = quantized(&m);
        assert_eq!(q.models_for("tract").unwrap().full.file, "rgbd.int8.tract.onnx");
        let e = q.models_for("ort").unwrap_err();
        assert!(
            e.contains("int8") && e.contains("'ort'") && e.contains("for: tract"),
            "{e}"
        );
        let mut none = q.clone();
        none.quantization = None;
        assert!(none.models_for("tract").unwrap_err().contains("without"));
    }

    #[test]
    fn a_bf16_manifest_runs_the_float32_graphs_on_tract_and_refuses_ort() {
        let m = manifest();
        let mut b = quantized(&m);
        b.precision = Precision::Bf16;
        let q = b.quantization.as_mut().unwrap();
        q.calibration = None;
        q.tract = Some(LowPrecisionGraphs {
            form: GraphForm::Bf16Products,
            weight_bits: 16,
            activations: Activations::S8,
            models: m.models.clone(),
        });
        let text = serde_json::to_string(&b).unwrap();
        for name in [
            "\"precision\":\"bf16\"",
            "\"form\":\"bf16-products\"",
            "\"weight_bits\":16",
        ] {
            assert!(text.contains(name), "{name} in {text}");
        }
        assert!(!text.contains("calibration"), "{text}");
        assert_eq!(serde_json::from_str::<Manifest>(&text).unwrap(), b);
        assert_eq!(b.required_format_version(), FORMAT_VERSION_QUANTIZED);
        assert_eq!(b.models_for("tract").unwrap(), &m.models);
        let e = b.models_for("ort").unwrap_err();
        assert!(e.contains("bf16") && e.contains("only tract runs it"), "{e}");
    }

    #[test]
    fn instruction_lookup_lists_the_known_ones() {
        let m = manifest();
        assert_eq!(m.instruction("open the door").unwrap(), &[0.25, 0.25]);
        let e = m.instruction("close it").unwrap_err();
        assert!(e.contains("\"close it\"") && e.contains("\"open the door\""), "{e}");
    }
}
