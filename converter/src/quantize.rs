//! `quantize`: an int8 artifact made from a packaged float32 student artifact.
//!
//! The Python stage (`python -m monolift_train quantize`) calibrates activation ranges on
//! demonstration windows and writes, per float32 graph and per backend, an int8 graph in the
//! form that backend runs in integer kernels (onnxruntime: QDQ; tract: QLinearConv /
//! QLinearMatMul), plus check windows the calibration did not see. This module decodes and
//! validates each graph, reads its interface, writes the artifact into a staging directory
//! (the float32 graphs stay: the reference the int8 ones are verified against and were made
//! from), verifies every int8 graph against the float32 one on each backend on the check
//! windows, and only then records the figures in the manifest and renames the directory
//! into place. An int8 graph off by more than the tolerance on more than the gate's share of
//! the windows (the 95th percentile of the per-window errors by default) is not packaged
//! (exit 3).
//!
//! ```text
//! OUT/student.onnx, encoder.onnx, temporal.onnx    the float32 graphs, as they were
//! OUT/<graph>.int8.ort.onnx                        QDQ (S8S8), per-channel weights (7-bit
//!                                                  by default: --ort-weight-bits)
//! OUT/<graph>.int8.tract.onnx                      QLinearConv / QLinearMatMul
//! OUT/manifest.json                                precision int8, format version 2
//! OUT.check.npz                                    the check windows (for `verify`)
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use monolift_artifact::hash::sha256_bytes;
use monolift_artifact::manifest::MANIFEST_FILE;
use monolift_artifact::{
    Activations, Artifact, Calibration, CalibrationMethod, FileEntry, GraphForm, LowPrecisionGraphs, ModelSpec, Models,
    Precision, Quantization, QuantizationCheck, Target, FORMAT_VERSION_QUANTIZED,
};
use monolift_runtime::backend::{self, BackendKind};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::{package, pipeline, proto, verify};

/// Default tolerance of an int8 graph against its float32 graph: |diff| of the action mean
/// and std in any dimension, in the controller's units, on the `GATE_QUANTILE` share of the
/// check windows. Meta-World actions span [-1, 1] per dimension, so this is 2.5% of the
/// range; the figures `verify` measured are in the manifest beside it.
pub const INT8_TOLERANCE: f32 = 0.05;

/// Default tolerance of a bf16 artifact against its float32 graphs (the same measure): bf16
/// keeps 8 significant bits of each weight and input, and the mt15-architecture student's
/// actions moved by at most 0.0004 on random frames (results/precision-zen5.md).
pub const BF16_TOLERANCE: f32 = 0.01;

/// Default gate quantile: the 95th percentile (nearest rank) of the check windows' errors,
/// each window's error its largest over the action dimensions. On trained students the
/// int8 error is heavy-tailed, so the max over W windows grows with W (the same graphs: 0.040
/// over 16 windows, 0.072 over 64), and a gate on it judged the draw rather than the graphs;
/// a quantile converges as windows are added (results/int8-gate.md).
pub const GATE_QUANTILE: f32 = 0.95;

/// Default number of check windows: at 16, the 95th percentile by nearest rank is the max; at
/// 64 it leaves the 3 largest out.
pub const CHECK_WINDOWS: u32 = 64;

pub use monolift_artifact::manifest::quantile_label;

/// What `OUT.check.npz` is called for an artifact directory `out`.
pub fn check_windows_path(out: &Path) -> PathBuf {
    let mut name = out
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_else(|| "artifact".into());
    name.push(".check.npz");
    out.with_file_name(name)
}

pub struct QuantizeOptions {
    pub python: PathBuf,
    pub root: PathBuf,
    pub precision: Precision,
    pub calibration: PathBuf,
    /// Frame budget of the calibration (H frames per window).
    pub frames: u32,
    pub method: CalibrationMethod,
    pub percentile: f64,
    pub backends: Vec<BackendKind>,
    pub seed: u64,
    pub check_windows: u32,
    pub tolerance: f32,
    /// The quantile of the check windows' errors gated on (`GATE_QUANTILE`; 1: the max).
    pub gate_quantile: f32,
    /// Weight bits of the onnxruntime graphs (7 or 8; tract's are 8).
    pub ort_weight_bits: u8,
    /// Activations of the onnxruntime graphs (tract's are int8).
    pub ort_activations: Activations,
    pub max_bytes: u64,
}

#[derive(Debug, Serialize)]
pub struct QuantizeReport {
    pub artifact: PathBuf,
    pub precision: Precision,
    pub calibration: Option<Calibration>,
    pub checks: Vec<QuantizationCheck>,
    pub files: BTreeMap<String, FileEntry>,
    pub check_windows: PathBuf,
}

/// `quantize.json` as the Python stage writes it (bf16: no calibration, no graphs).
#[derive(Deserialize)]
struct StageReport {
    calibration: Option<Calibration>,
    /// role -> backend -> graph
    graphs: BTreeMap<String, BTreeMap<String, StageGraph>>,
    /// backend -> weight bits
    weight_bits: BTreeMap<String, u8>,
    /// backend -> activations (`s8`, `u8`); absent: s8
    #[serde(default)]
    activations: BTreeMap<String, String>,
    check: StageCheck,
}

#[derive(Deserialize)]
struct StageGraph {
    file: String,
}

#[derive(Deserialize)]
struct StageCheck {
    file: String,
}

fn form(kind: BackendKind, precision: Precision) -> GraphForm {
    match (precision, kind) {
        (Precision::Bf16, _) => GraphForm::Bf16Products,
        (_, BackendKind::Ort) => GraphForm::Qdq,
        (_, BackendKind::Tract) => GraphForm::QOperator,
    }
}

/// Quantise the float32 artifact `artifact_dir` into the artifact directory `out`.
pub fn quantize(artifact_dir: &Path, out: &Path, o: &QuantizeOptions) -> Result<QuantizeReport> {
    if o.precision.is_fp32() {
        return Err(Error::Invalid(format!(
            "--precision {}: quantize makes int8 and bf16 artifacts (a float32 artifact is what `package` writes)",
            o.precision
        )));
    }
    if !matches!(o.ort_weight_bits, 7 | 8) {
        return Err(Error::Invalid(format!(
            "--ort-weight-bits {}: 7 or 8",
            o.ort_weight_bits
        )));
    }
    if !(o.tolerance.is_finite() && o.tolerance > 0.0) {
        return Err(Error::Invalid(format!(
            "--tolerance {} is not a positive number",
            o.tolerance
        )));
    }
    if !(o.gate_quantile > 0.0 && o.gate_quantile <= 1.0) {
        return Err(Error::Invalid(format!(
            "--gate-quantile {} is not in (0, 1] (0.95: the 95th percentile of the check windows' \
             errors; 1: the largest)",
            o.gate_quantile
        )));
    }
    let art = Artifact::load(artifact_dir)?;
    let m = &art.manifest;
    if !m.precision.is_fp32() {
        return Err(Error::Invalid(format!(
            "{}: already {}; quantise the float32 artifact it was made from",
            artifact_dir.display(),
            m.precision
        )));
    }
    if m.target != Target::Student {
        return Err(Error::Invalid(format!(
            "{}: target {}; quantize takes student artifacts",
            artifact_dir.display(),
            m.target
        )));
    }
    let mut backends: Vec<BackendKind> = Vec::new();
    for &b in &o.backends {
        if !backends.contains(&b) {
            backends.push(b);
        }
    }
    if o.precision == Precision::Bf16 {
        // bf16 products are tract's (our kernels); onnxruntime has no bf16 CPU kernels
        if backends.contains(&BackendKind::Ort) {
            eprintln!("[quantize] bf16: graphs for tract only (onnxruntime runs no bf16 on the CPU)");
        }
        backends.retain(|&b| b == BackendKind::Tract);
        if backends.is_empty() {
            return Err(Error::Invalid(
                "--precision bf16 --backends names no tract: bf16 products are the tract backend's".into(),
            ));
        }
        backend::bf16_products().map_err(|e| {
            Error::Invalid(format!(
                "--precision bf16: this machine cannot run, so cannot verify, a bf16 artifact: {e}"
            ))
        })?;
    }
    if backends.is_empty() {
        return Err(Error::Invalid("--backends names no backend".into()));
    }
    for &b in &backends {
        if !backend::built(b) {
            return Err(Error::Invalid(format!(
                "--backends {0}: this build cannot run {0}, so it could not verify the {0} graphs \
                 (rebuild with `--features monolift-runtime/{0}`, or leave {0} out)",
                b.as_str()
            )));
        }
    }
    if !o.calibration.is_file() {
        return Err(Error::Invalid(format!(
            "{}: calibration data not found",
            o.calibration.display()
        )));
    }
    if let (Ok(a), Ok(b)) = (artifact_dir.canonicalize(), out.canonicalize()) {
        if a == b {
            return Err(Error::WouldOverwriteInput { path: out.into() });
        }
    }
    let staging = package::sibling(out, "quantize");
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).map_err(|source| Error::Write {
        path: staging.clone(),
        source,
    })?;
    let result = build(&art, &staging, out, &backends, o);
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    result
}

fn build(
    art: &Artifact,
    staging: &Path,
    out: &Path,
    backends: &[BackendKind],
    o: &QuantizeOptions,
) -> Result<QuantizeReport> {
    let names: Vec<&str> = backends.iter().map(|b| b.as_str()).collect();
    let abs = |p: &Path| std::path::absolute(p).map(|p| p.display().to_string());
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Read { path, source }
    };
    let args: Vec<String> = vec![
        "quantize".into(),
        "--artifact".into(),
        abs(&art.dir).map_err(io(&art.dir))?,
        "--calibration".into(),
        abs(&o.calibration).map_err(io(&o.calibration))?,
        "--out-dir".into(),
        abs(staging).map_err(io(staging))?,
        "--frames".into(),
        o.frames.to_string(),
        "--method".into(),
        o.method.as_str().into(),
        "--percentile".into(),
        o.percentile.to_string(),
        "--backends".into(),
        names.join(","),
        "--seed".into(),
        o.seed.to_string(),
        "--check-windows".into(),
        o.check_windows.to_string(),
        "--ort-weight-bits".into(),
        o.ort_weight_bits.to_string(),
        "--ort-activations".into(),
        o.ort_activations.as_str().into(),
        "--precision".into(),
        o.precision.as_str().into(),
    ];
    // the stage's exit 2 is bad input (wrong image size, no frames): ours too
    pipeline::python_stage_input(&o.python, &o.root, "quantize", &args)?;
    let report_path = staging.join("quantize.json");
    let text = std::fs::read(&report_path).map_err(io(&report_path))?;
    let stage: StageReport = serde_json::from_slice(&text).map_err(|e| Error::Stage {
        stage: "quantize".into(),
        detail: format!("{}: {e}", report_path.display()),
    })?;
    let m = &art.manifest;
    let mut manifest = m.clone();
    let mut files = m.files.clone();
    let mut q = Quantization {
        calibration: stage.calibration,
        tract: None,
        ort: None,
        tolerance: o.tolerance,
        gate_quantile: Some(o.gate_quantile),
        checks: Vec::new(),
    };
    for &kind in backends {
        if o.precision == Precision::Bf16 {
            // the float32 graphs themselves, run with bf16 products
            q.tract = Some(LowPrecisionGraphs {
                form: form(kind, o.precision),
                weight_bits: 16,
                activations: Activations::S8,
                models: m.models.clone(),
            });
            continue;
        }
        let mut spec_of = |role: &str, fp32: &ModelSpec| -> Result<ModelSpec> {
            let file = &stage
                .graphs
                .get(role)
                .and_then(|g| g.get(kind.as_str()))
                .ok_or_else(|| Error::Stage {
                    stage: "quantize".into(),
                    detail: format!("no {} graph for {} ({role})", kind.as_str(), fp32.file),
                })?
                .file;
            let path = staging.join(file);
            let mut model = proto::read_model(&path, o.max_bytes)?;
            // The quantiser keeps the intermediate shapes its shape inference found, with
            // symbols of its own where the float32 graph has fixed sizes; they are hints
            // (ONNX: optional), and tract refuses a model whose hints conflict with the
            // sizes the runtime fixes. The interface stays declared on the inputs and outputs.
            model.graph.mut_or_insert_default().value_info.clear();
            crate::validate::validate(&model, Some(staging))?;
            let spec = package::model_spec(&model, file)?;
            let bytes = proto::encode(&model)?;
            proto::write_atomic(&path, &bytes)?;
            files.insert(
                file.clone(),
                FileEntry {
                    sha256: sha256_bytes(&bytes),
                    bytes: bytes.len() as u64,
                },
            );
            Ok(spec)
        };
        let f = &m.models;
        let models = Models {
            full: spec_of("full", &f.full)?,
            encoder: f.encoder.as_ref().map(|s| spec_of("encoder", s)).transpose()?,
            temporal: f.temporal.as_ref().map(|s| spec_of("temporal", s)).transpose()?,
            depth: None,
            teacher: None,
        };
        let weight_bits = *stage.weight_bits.get(kind.as_str()).ok_or_else(|| Error::Stage {
            stage: "quantize".into(),
            detail: format!("quantize.json gives no weight bits for {}", kind.as_str()),
        })?;
        let activations = match stage.activations.get(kind.as_str()).map(String::as_str) {
            None | Some("s8") => Activations::S8,
            Some("u8") => Activations::U8,
            Some(other) => {
                return Err(Error::Stage {
                    stage: "quantize".into(),
                    detail: format!("quantize.json gives activations {other:?} for {}", kind.as_str()),
                })
            }
        };
        let g = Some(LowPrecisionGraphs {
            form: form(kind, o.precision),
            weight_bits,
            activations,
            models,
        });
        match kind {
            BackendKind::Tract => q.tract = g,
            BackendKind::Ort => q.ort = g,
        }
    }
    // the float32 graphs and every other file, as they were
    for name in m.files.keys() {
        let (from, to) = (art.dir.join(name), staging.join(name));
        std::fs::copy(&from, &to).map_err(|source| Error::Write { path: to, source })?;
    }
    let _ = std::fs::remove_file(&report_path);
    let check = staging.join(&stage.check.file);
    manifest.format_version = FORMAT_VERSION_QUANTIZED;
    manifest.precision = o.precision;
    manifest.quantization = Some(q);
    manifest.files = files;
    let write_manifest = |mf: &mut monolift_artifact::Manifest| -> Result<()> {
        mf.seal();
        let text = serde_json::to_vec_pretty(mf).map_err(|e| Error::Invalid(e.to_string()))?;
        proto::write_atomic(&staging.join(MANIFEST_FILE), &text)
    };
    write_manifest(&mut manifest)?;
    // verify the staged artifact as the runtime loads it (hashes, interfaces, precision)
    let staged = Artifact::load(staging)?;
    let checks = verify::verify_quantized(&staged, &check, backends)?;
    let label = quantile_label(o.gate_quantile);
    for c in &checks {
        eprintln!(
            "[quantize] {} {:<7} {:<19} max |diff| {:.3e}  {label} {:.3e}  mean {:.3e}  tolerance {:.0e}  {}",
            manifest.precision,
            c.backend,
            c.output,
            c.max_abs_diff,
            c.gated(),
            c.mean_abs_diff,
            c.tolerance,
            if verify::within(c) { "ok" } else { "FAILED" }
        );
    }
    let failed: Vec<String> = checks
        .iter()
        .filter(|c| !verify::within(c))
        .map(|c| {
            format!(
                "{} {} {label} {:.3e} > {:.0e}",
                c.backend,
                c.output,
                c.gated(),
                c.tolerance
            )
        })
        .collect();
    if !failed.is_empty() {
        return Err(Error::Verify(format!(
            "the {} graphs differ from the float32 ones by more than the tolerance (action units) on \
             the check windows ({label} over {} windows): {}; nothing was written to {} (another \
             --method or more --frames may come closer; a larger --tolerance packages it, and \
             benches/precision_closed_loop.py shows what the int8 graphs do in closed loop)",
            manifest.precision,
            o.check_windows,
            failed.join("; "),
            out.display()
        )));
    }
    if let Some(q) = manifest.quantization.as_mut() {
        q.checks = checks.clone();
    }
    write_manifest(&mut manifest)?;
    let windows = check_windows_path(out);
    std::fs::rename(&check, &windows).map_err(|source| Error::Write {
        path: windows.clone(),
        source,
    })?;
    package::replace_dir(staging, out)?;
    let calibration = manifest.quantization.as_ref().and_then(|q| q.calibration.clone());
    Ok(QuantizeReport {
        artifact: out.into(),
        precision: manifest.precision,
        calibration,
        checks,
        files: manifest.files,
        check_windows: windows,
    })
}
