//! `package`: the edge artifact directory.
//!
//! ```text
//! ARTIFACT/student.onnx    full-window student (rgb + instruction -> action mean, std)
//! ARTIFACT/encoder.onnx    per-frame encoder (one frame -> spatial tokens)
//! ARTIFACT/temporal.onnx   H frames' tokens + instruction -> action mean, std
//! ARTIFACT/manifest.json   everything the runtime needs, sha256 of every file
//! ```
//! Written into a temporary directory beside the target and renamed into place, so a
//! reader sees the old artifact or the new one, never a mix.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use monolift_artifact::hash::sha256_bytes;
use monolift_artifact::manifest::{
    ActionSpec, DType, DatasetSource, DepthEstimator, FileEntry, HistoryPadding, ImageSpec, Manifest, ModelSpec,
    Models, Provenance, Target, TensorNames, TensorSpec, FORMAT_VERSION, MANIFEST_FILE,
};
use onnx_protobuf::{ModelProto, ValueInfoProto};
use serde::Serialize;

use crate::contract as c;
use crate::error::{Error, Result};
use crate::inspect::{declared, parameters};
use crate::passes::split::{split, SplitReport};
use crate::passes::strip::{strip, StripReport};
use crate::proto;

pub const STUDENT_FILE: &str = "student.onnx";
pub const ENCODER_FILE: &str = "encoder.onnx";
pub const TEMPORAL_FILE: &str = "temporal.onnx";

/// The metadata the export recorded, parsed.
#[derive(Debug, Clone)]
pub struct ExportMeta {
    pub variant: String,
    pub config_sha256: String,
    pub history: usize,
    pub image: (u32, u32),
    pub action: ActionSpec,
    pub boundary: Option<String>,
    pub train_step: u64,
    pub padding: HistoryPadding,
    pub control_rate_hz: f64,
    pub instructions: BTreeMap<String, Vec<f32>>,
    pub dataset: Option<DatasetSource>,
}

fn meta_map(m: &ModelProto) -> BTreeMap<&str, &str> {
    m.metadata_props
        .iter()
        .map(|p| (p.key.as_str(), p.value.as_str()))
        .collect()
}

fn get<'a>(meta: &BTreeMap<&str, &'a str>, key: &str) -> Result<&'a str> {
    meta.get(key).copied().ok_or_else(|| Error::Metadata {
        key: key.into(),
        detail: "missing (was the model exported by monolift_train?)".into(),
    })
}

fn parse<T: std::str::FromStr>(meta: &BTreeMap<&str, &str>, key: &str) -> Result<T> {
    let v = get(meta, key)?;
    v.trim().parse().map_err(|_| Error::Metadata {
        key: key.into(),
        detail: format!("cannot parse {v:?}"),
    })
}

fn json<T: serde::de::DeserializeOwned>(meta: &BTreeMap<&str, &str>, key: &str) -> Result<T> {
    serde_json::from_str(get(meta, key)?).map_err(|e| Error::Metadata {
        key: key.into(),
        detail: e.to_string(),
    })
}

/// The target a build deploys for an export: the student, or for the RGB+Depth variant
/// (`loss.variant = "rgbd"`, no student) the baseline on sensor depth. A teacher trained on
/// estimated heatmaps (`data.depth_source = "depth-anything-v2:..."`) needs that estimator
/// at inference: `package --target rgbd --depth-model` with its export.
pub fn build_target(joint: &ModelProto) -> Result<Deploy> {
    let meta = meta_map(joint);
    if get(&meta, c::META_VARIANT)? != "rgbd" {
        return Ok(Deploy::Student);
    }
    let cfg: serde_json::Value = json(&meta, c::META_CONFIG)?;
    match cfg.pointer("/data/depth_source").and_then(|v| v.as_str()) {
        Some("sim") | None => Ok(Deploy::RgbdSensor),
        Some(other) => Err(Error::Invalid(format!(
            "the rgbd variant was trained on heatmaps from {other:?}, so it needs that estimator at inference: \
             export it (`python -m monolift_train export-depth --weights DIR -o depth.onnx`) and run \
             `monolift-compile package JOINT.onnx -o DIR --target rgbd --depth-model depth.onnx`"
        ))),
    }
}

impl ExportMeta {
    pub fn read(m: &ModelProto) -> Result<ExportMeta> {
        let meta = meta_map(m);
        let format: u32 = parse(&meta, c::META_FORMAT)?;
        if format != c::FORMAT_VERSION {
            return Err(Error::Metadata {
                key: c::META_FORMAT.into(),
                detail: format!("contract version {format}, this compiler reads {}", c::FORMAT_VERSION),
            });
        }
        let size = get(&meta, c::META_IMAGE_SIZE)?;
        let image = size
            .split_once(',')
            .and_then(|(h, w)| Some((h.trim().parse().ok()?, w.trim().parse().ok()?)))
            .ok_or_else(|| Error::Metadata {
                key: c::META_IMAGE_SIZE.into(),
                detail: format!("expected \"h,w\", got {size:?}"),
            })?;
        let dim: usize = parse(&meta, c::META_ACTION_DIM)?;
        let action = ActionSpec {
            dim,
            mean: json(&meta, c::META_ACTION_MEAN)?,
            std: json(&meta, c::META_ACTION_STD)?,
            low: json(&meta, c::META_ACTION_LOW)?,
            high: json(&meta, c::META_ACTION_HIGH)?,
        };
        for (key, v) in [
            (c::META_ACTION_MEAN, &action.mean),
            (c::META_ACTION_STD, &action.std),
            (c::META_ACTION_LOW, &action.low),
            (c::META_ACTION_HIGH, &action.high),
        ] {
            if v.len() != dim {
                return Err(Error::Metadata {
                    key: key.into(),
                    detail: format!("{} entries, action_dim is {dim}", v.len()),
                });
            }
        }
        Ok(ExportMeta {
            variant: get(&meta, c::META_VARIANT)?.to_string(),
            config_sha256: get(&meta, c::META_CONFIG_HASH)?.to_string(),
            history: parse(&meta, c::META_HISTORY)?,
            image,
            action,
            boundary: meta.get(c::META_ENCODER_BOUNDARY).map(|s| s.to_string()),
            train_step: parse(&meta, c::META_TRAIN_STEP)?,
            padding: HistoryPadding::parse(get(&meta, c::META_PAD_MODE)?).map_err(|detail| Error::Metadata {
                key: c::META_PAD_MODE.into(),
                detail,
            })?,
            control_rate_hz: parse(&meta, c::META_CONTROL_RATE)?,
            instructions: json(&meta, c::META_INSTRUCTIONS)?,
            dataset: if meta.contains_key(c::META_DATASET) {
                Some(json(&meta, c::META_DATASET)?)
            } else {
                None
            },
        })
    }
}

fn tensor_spec(v: &ValueInfoProto) -> Result<TensorSpec> {
    let (et, shape) = declared(v).ok_or_else(|| Error::Invalid(format!("'{}' is not a tensor", v.name)))?;
    let dtype = match et {
        1 => DType::Float32,
        2 => DType::Uint8,
        7 => DType::Int64,
        other => {
            return Err(Error::Invalid(format!(
                "'{}' has element type {other}; the runtime takes float32, uint8, int64",
                v.name
            )))
        }
    };
    Ok(TensorSpec {
        name: v.name.clone(),
        dtype,
        shape,
    })
}

pub fn model_spec(m: &ModelProto, file: &str) -> Result<ModelSpec> {
    let g = m
        .graph
        .as_ref()
        .ok_or_else(|| Error::Invalid("the model has no graph".into()))?;
    let inits: std::collections::HashSet<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
    Ok(ModelSpec {
        file: file.into(),
        inputs: g
            .input
            .iter()
            .filter(|i| !inits.contains(i.name.as_str()))
            .map(tensor_spec)
            .collect::<Result<_>>()?,
        outputs: g.output.iter().map(tensor_spec).collect::<Result<_>>()?,
        parameters: parameters(m).total,
    })
}

/// The student and its streaming pair, cut from a joint export.
pub struct StudentGraphs {
    pub student: ModelProto,
    pub encoder: ModelProto,
    pub temporal: ModelProto,
    pub strip: StripReport,
    pub split: SplitReport,
}

/// Strip the teacher from `joint` and split the student at the boundary.
pub fn student_graphs(joint: &ModelProto, meta: &ExportMeta) -> Result<StudentGraphs> {
    let outs = vec![c::STUDENT_ACTION_MEAN.to_string(), c::STUDENT_ACTION_STD.to_string()];
    let boundary = meta.boundary.clone().ok_or_else(|| Error::Metadata {
        key: c::META_ENCODER_BOUNDARY.into(),
        detail: format!("missing: the '{}' export has no student", meta.variant),
    })?;
    let mut student = joint.clone();
    let mut with_boundary = outs.clone();
    with_boundary.push(boundary.clone());
    // First keep the boundary too, so split can find its type; then the deployable model.
    strip(&mut student, &with_boundary)?;
    let (encoder, temporal, split_rep) = split(&student, &boundary, &outs, 1)?;
    let mut full = joint.clone();
    let strip_rep = strip(&mut full, &outs)?;
    Ok(StudentGraphs {
        student: full,
        encoder,
        temporal,
        strip: strip_rep,
        split: split_rep,
    })
}

#[derive(Debug, Serialize)]
pub struct PackageReport {
    pub artifact: PathBuf,
    pub strip: StripReport,
    pub split: SplitReport,
    pub parameters: BTreeMap<String, u64>,
    pub files: BTreeMap<String, FileEntry>,
}

/// What the artifact deploys, with what its build needs: the manifest's [`Target`] plus,
/// for `rgbd`, the depth estimator to compose in front of the teacher.
#[derive(Clone, Debug, PartialEq)]
pub enum Deploy {
    /// The MonoLift student: RGB only (`--target student`).
    Student,
    /// The RGB+Depth baseline with a depth estimator composed in front of the teacher: RGB
    /// only in (`--target rgbd --depth-model DEPTH.onnx`).
    Rgbd { depth_model: PathBuf },
    /// The RGB+Depth baseline on a depth sensor's (or the simulator's) metric depth: RGB and
    /// depth in, the heatmap made in the graph (`--target rgbd-sensor`).
    RgbdSensor,
}

impl Deploy {
    /// The manifest's `target`.
    pub fn target(&self) -> Target {
        match self {
            Deploy::Student => Target::Student,
            Deploy::Rgbd { .. } => Target::Rgbd,
            Deploy::RgbdSensor => Target::RgbdSensor,
        }
    }
}

pub struct PackageOptions {
    pub git_commit: String,
    pub max_bytes: u64,
    pub target: Deploy,
}

pub const RGBD_FILE: &str = "rgbd.onnx";
pub const DEPTH_FILE: &str = "depth.onnx";
pub const TEACHER_FILE: &str = "teacher.onnx";

/// Compile `joint_path` into the artifact directory `out`.
pub fn package(joint_path: &Path, out: &Path, opts: &PackageOptions) -> Result<PackageReport> {
    let joint_bytes = std::fs::read(joint_path).map_err(|source| Error::Read {
        path: joint_path.into(),
        source,
    })?;
    if joint_bytes.len() as u64 > opts.max_bytes {
        return Err(Error::TooLarge {
            path: joint_path.into(),
            bytes: joint_bytes.len() as u64,
            cap: opts.max_bytes,
        });
    }
    let joint = proto::decode(&joint_bytes, joint_path)?;
    crate::validate::validate(&joint, joint_path.parent())?;
    let meta = ExportMeta::read(&joint)?;
    if let (Ok(o), Ok(i)) = (out.canonicalize(), joint_path.canonicalize()) {
        if i.starts_with(&o) {
            return Err(Error::WouldOverwriteInput { path: out.into() });
        }
    }
    match &opts.target {
        Deploy::Rgbd { depth_model } => return package_rgbd(&joint, &joint_bytes, &meta, Some(depth_model), out, opts),
        Deploy::RgbdSensor => return package_rgbd(&joint, &joint_bytes, &meta, None, out, opts),
        Deploy::Student => {}
    }
    let sg = student_graphs(&joint, &meta)?;

    let files: Vec<(&str, Vec<u8>)> = vec![
        (STUDENT_FILE, proto::encode(&sg.student)?),
        (ENCODER_FILE, proto::encode(&sg.encoder)?),
        (TEMPORAL_FILE, proto::encode(&sg.temporal)?),
    ];
    let full = model_spec(&sg.student, STUDENT_FILE)?;
    let encoder = model_spec(&sg.encoder, ENCODER_FILE)?;
    let temporal = model_spec(&sg.temporal, TEMPORAL_FILE)?;
    let mut parameters = BTreeMap::new();
    parameters.insert("student".to_string(), full.parameters);
    parameters.insert("encoder".to_string(), encoder.parameters);
    parameters.insert("temporal".to_string(), temporal.parameters);
    let models = Models {
        full,
        encoder: Some(encoder),
        temporal: Some(temporal),
        depth: None,
        teacher: None,
    };
    let tensors = TensorNames {
        rgb: c::RGB.into(),
        instruction: c::INSTRUCTION.into(),
        action_mean: c::STUDENT_ACTION_MEAN.into(),
        action_std: c::STUDENT_ACTION_STD.into(),
        boundary: meta.boundary.clone(),
        depth_heatmap: None,
        depth: None,
    };
    let compiler = format!("monolift-compile {}", env!("CARGO_PKG_VERSION"));
    let file_entries = write_artifact(
        out,
        Target::Student,
        models,
        tensors,
        &meta,
        &joint_bytes,
        opts,
        compiler,
        None,
        files,
    )?;
    Ok(PackageReport {
        artifact: out.into(),
        strip: sg.strip,
        split: sg.split,
        parameters,
        files: file_entries,
    })
}

/// The RGB+Depth baselines. With `depth_path` (an estimator graph): estimator + heatmap
/// ops + teacher, RGB in, action out. Without (`rgbd-sensor`): heatmap ops on a sensor's
/// metric depth + teacher, RGB and depth in. `rgbd.onnx` is the whole window in one graph;
/// `depth.onnx` (the same graph cut at `depth_heatmap`, one frame per call) and
/// `teacher.onnx` (the fused policy) are its streaming pair, so a step makes the heatmap
/// once, for the new frame, as a deployment would.
fn package_rgbd(
    joint: &ModelProto,
    joint_bytes: &[u8],
    meta: &ExportMeta,
    depth_path: Option<&Path>,
    out: &Path,
    opts: &PackageOptions,
) -> Result<PackageReport> {
    let outs = vec![c::TEACHER_ACTION_MEAN.to_string(), c::TEACHER_ACTION_STD.to_string()];
    let mut teacher = joint.clone();
    let strip_rep = strip(&mut teacher, &outs)?;
    let lut = crate::passes::compose::lut_from_metadata(joint)?;
    let range = crate::passes::compose::range_from_metadata(joint)?;
    let (h, w) = (meta.image.0 as i64, meta.image.1 as i64);
    if let (Some((near, far)), Some(_)) = (range, depth_path) {
        return Err(Error::Invalid(format!(
            "the teacher was trained on heatmaps of metric depth on the fixed range [{near}, {far}] m \
             (data.heatmap_range); a depth estimator's relative depth has no metres to put on that \
             range: package it for sensor depth (--target rgbd-sensor), or train it with per-frame \
             heatmaps"
        )));
    }
    let depth = match depth_path {
        Some(p) => {
            let d = proto::read_model(p, opts.max_bytes)?;
            crate::validate::validate(&d, p.parent())?;
            Some(d)
        }
        None => None,
    };
    let composed = match &depth {
        Some(d) => crate::passes::compose::compose_rgbd(&teacher, d, &lut, h, w)?,
        None => crate::passes::compose::compose_rgbd_sensor(&teacher, &lut, range, h, w)?,
    };
    crate::validate::validate(&composed, None)?;
    let depth_input = if depth.is_some() { c::RGB } else { c::SENSOR_DEPTH };
    let per_frame = depth_per_frame(&composed, depth_input)?;
    let full = model_spec(&composed, RGBD_FILE)?;
    let depth_spec = model_spec(&per_frame, DEPTH_FILE)?;
    let teacher_spec = model_spec(&teacher, TEACHER_FILE)?;
    let files = vec![
        (RGBD_FILE, proto::encode(&composed)?),
        (DEPTH_FILE, proto::encode(&per_frame)?),
        (TEACHER_FILE, proto::encode(&teacher)?),
    ];
    let mut parameters = BTreeMap::new();
    parameters.insert("rgbd".to_string(), full.parameters);
    if let Some(d) = &depth {
        parameters.insert("depth_estimator".to_string(), parameters_of(d));
    }
    parameters.insert("depth".to_string(), depth_spec.parameters);
    parameters.insert("teacher".to_string(), teacher_spec.parameters);
    let tensors = TensorNames {
        rgb: c::RGB.into(),
        instruction: c::INSTRUCTION.into(),
        action_mean: c::TEACHER_ACTION_MEAN.into(),
        action_std: c::TEACHER_ACTION_STD.into(),
        boundary: None,
        depth_heatmap: Some(c::DEPTH_HEATMAP.into()),
        depth: depth.is_none().then(|| c::SENSOR_DEPTH.into()),
    };
    let compiler = match depth_path {
        Some(p) => format!(
            "monolift-compile {} (rgbd, depth model {})",
            env!("CARGO_PKG_VERSION"),
            p.display()
        ),
        None => format!("monolift-compile {} (rgbd-sensor)", env!("CARGO_PKG_VERSION")),
    };
    let models = Models {
        full,
        encoder: None,
        temporal: None,
        depth: Some(depth_spec),
        teacher: Some(teacher_spec),
    };
    let estimator = match &depth {
        Some(d) => {
            let dmeta = meta_map(d);
            Some(DepthEstimator {
                variant: dmeta.get(c::META_DEPTH_VARIANT).unwrap_or(&"").to_string(),
                weights: dmeta
                    .get(c::META_DEPTH_WEIGHTS)
                    .map(|s| s.to_string())
                    .unwrap_or_else(|| "unknown (not exported by monolift_train export-depth)".into()),
                input_size: crate::passes::compose::estimator_side(d)? as u32,
                parameters: parameters_of(d),
                architecture_parameters: dmeta.get(c::META_DEPTH_ARCH_PARAMS).and_then(|s| s.parse().ok()),
            })
        }
        None => None,
    };
    let file_entries = write_artifact(
        out,
        opts.target.target(),
        models,
        tensors,
        meta,
        joint_bytes,
        opts,
        compiler,
        estimator,
        files,
    )?;
    let split = SplitReport {
        boundary: c::DEPTH_HEATMAP.into(),
        encoder_inputs: vec![depth_input.into()],
        encoder_nodes: 0,
        temporal_inputs: vec![],
        temporal_nodes: 0,
    };
    Ok(PackageReport {
        artifact: out.into(),
        strip: strip_rep,
        split,
        parameters,
        files: file_entries,
    })
}

/// The composed graph cut at `depth_heatmap`, with the frame axis of `input` (`rgb`, or
/// the sensor's `depth`) and of the heatmap fixed to 1: one new frame in, its heatmap out.
fn depth_per_frame(composed: &ModelProto, input: &str) -> Result<ModelProto> {
    use crate::passes::shapes::{drop_value_info, fix_input_dim, set_dim};
    let mut m = composed.clone();
    strip(&mut m, &[c::DEPTH_HEATMAP.to_string()])?;
    drop_value_info(&mut m);
    fix_input_dim(&mut m, input, 1, 1)?;
    let g = m.graph.as_mut().expect("strip keeps the graph");
    for o in g.output.iter_mut() {
        set_dim(o, 1, onnx_protobuf::tensor_shape_proto::dimension::Value::DimValue(1))?;
    }
    Ok(m)
}

/// Hash `files`, write them with a sealed manifest (atomically); returns the file entries.
#[allow(clippy::too_many_arguments)]
fn write_artifact(
    out: &Path,
    target: Target,
    models: Models,
    tensors: TensorNames,
    meta: &ExportMeta,
    joint_bytes: &[u8],
    opts: &PackageOptions,
    compiler: String,
    depth_estimator: Option<DepthEstimator>,
    mut files: Vec<(&str, Vec<u8>)>,
) -> Result<BTreeMap<String, FileEntry>> {
    let entries: BTreeMap<String, FileEntry> = files
        .iter()
        .map(|(n, b)| {
            (
                n.to_string(),
                FileEntry {
                    sha256: sha256_bytes(b),
                    bytes: b.len() as u64,
                },
            )
        })
        .collect();
    let mut manifest = Manifest {
        format_version: FORMAT_VERSION,
        target,
        models,
        tensors,
        image: ImageSpec {
            height: meta.image.0,
            width: meta.image.1,
            channels: 3,
        },
        history: meta.history,
        history_padding: meta.padding,
        action: meta.action.clone(),
        control_rate_hz: meta.control_rate_hz,
        instruction_dim: 384,
        instructions: meta.instructions.clone(),
        files: entries.clone(),
        provenance: Provenance {
            config_sha256: meta.config_sha256.clone(),
            git_commit: opts.git_commit.clone(),
            train_step: meta.train_step,
            variant: meta.variant.clone(),
            source_sha256: sha256_bytes(joint_bytes),
            compiler,
        },
        depth_estimator,
        dataset: meta.dataset.clone(),
        precision: monolift_artifact::Precision::Fp32,
        quantization: None,
        manifest_sha256: String::new(),
    };
    manifest.seal();
    let text = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::Invalid(e.to_string()))?;
    files.push((MANIFEST_FILE, text));
    write_dir_atomic(out, &files)?;
    Ok(entries)
}

fn parameters_of(m: &ModelProto) -> u64 {
    parameters(m).total
}

/// Write `files` into a fresh directory and move it to `out` (replacing an old one).
pub fn write_dir_atomic(out: &Path, files: &[(&str, Vec<u8>)]) -> Result<()> {
    let werr = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Write { path, source }
    };
    let tmp = sibling(out, "tmp");
    if let Some(parent) = tmp.parent() {
        std::fs::create_dir_all(parent).map_err(werr(parent))?;
    }
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir(&tmp).map_err(werr(&tmp))?;
    let result = (|| {
        for (n, bytes) in files {
            std::fs::write(tmp.join(n), bytes).map_err(werr(&tmp.join(n)))?;
        }
        replace_dir(&tmp, out)
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

/// A hidden working path beside `out` for this process: `PARENT/.NAME.PID.WHAT`.
pub fn sibling(out: &Path, what: &str) -> PathBuf {
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "artifact".into());
    parent.join(format!(".{name}.{}.{what}", std::process::id()))
}

/// Put the finished directory `tmp` (a sibling of `out`) in place of `out` by renames: a
/// reader sees the old directory or the new one, never a mix.
pub fn replace_dir(tmp: &Path, out: &Path) -> Result<()> {
    let werr = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Write { path, source }
    };
    let old = sibling(out, "old");
    if out.exists() {
        std::fs::rename(out, &old).map_err(werr(out))?;
    }
    std::fs::rename(tmp, out).map_err(werr(out))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}
