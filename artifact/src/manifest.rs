//! `manifest.json`: what an edge artifact promises (DESIGN.md, "What the edge artifact
//! promises"). monolift-compile writes it, monolift-run reads it; this struct is the one
//! definition both use, so every field name exists once on the Rust side. A field with a
//! closed set of values is an enum here, so a value outside it is refused when the
//! manifest is parsed, naming the values allowed.

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

/// The manifest format this build reads and writes. Bump on any incompatible change.
pub const FORMAT_VERSION: u32 = 1;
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

    #[test]
    fn instruction_lookup_lists_the_known_ones() {
        let m = manifest();
        assert_eq!(m.instruction("open the door").unwrap(), &[0.25, 0.25]);
        let e = m.instruction("close it").unwrap_err();
        assert!(e.contains("\"close it\"") && e.contains("\"open the door\""), "{e}");
    }
}
