//! Loading an edge artifact: the manifest format version and the sha256 of every file
//! are checked before anything runs. A tampered, incomplete or mismatched artifact is
//! refused with an error naming the file.
//!
//! The self-hash guards against accidents only: whoever edits a manifest can re-seal it.
//! So nothing the manifest says is trusted further than this module checks it, before
//! anything is allocated from it: every size has an upper bound ([`limits`]), every model
//! file is hashed, and every model file's own declared interface (decoded from the file,
//! [`crate::declared`]) must be the one the manifest lists, whose shapes must in turn agree
//! with the manifest's image size, H, action and instruction dimensions.

use std::path::{Path, PathBuf};

use crate::hash::{sha256_bytes, sha256_file};
use crate::manifest::{
    Dim, Manifest, ModelSpec, Target, TensorSpec, FORMAT_VERSION, FORMAT_VERSION_QUANTIZED, MANIFEST_FILE,
};

/// Upper bounds on what a manifest may ask for; anything above is refused at load.
pub mod limits {
    /// Image height and width (a 4096 x 4096 RGB frame is 48 MiB).
    pub const MAX_IMAGE_SIDE: u32 = 4096;
    /// H, frames in the window.
    pub const MAX_HISTORY: usize = 256;
    pub const MAX_ACTION_DIM: usize = 256;
    pub const MAX_INSTRUCTION_DIM: usize = 4096;
    /// Entries of the instruction table.
    pub const MAX_INSTRUCTIONS: usize = 65_536;
    /// Files listed in the manifest.
    pub const MAX_FILES: usize = 64;
    /// One model file (Depth Anything V2 vitl in an rgbd artifact is ~1.3 GB).
    pub const MAX_MODEL_BYTES: u64 = 4 << 30;
    /// The control rate, Hz.
    pub const MAX_CONTROL_RATE_HZ: f64 = 10_000.0;
}

#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("{0}: artifact directory not found")]
    NotFound(PathBuf),
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a valid manifest: {detail}")]
    BadManifest { path: PathBuf, detail: String },
    #[error("{path}: manifest format version {found}, this build reads {FORMAT_VERSION} to {expected}")]
    Version { path: PathBuf, found: u32, expected: u32 },
    #[error("{path}: listed in the manifest but missing (incomplete artifact)")]
    Missing { path: PathBuf },
    #[error("{path}: sha256 {found} does not match the manifest's {expected} (tampered or corrupt)")]
    Hash {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error("{path}: {found} bytes, the manifest says {expected}")]
    Size { path: PathBuf, expected: u64, found: u64 },
    #[error("{path}: {detail}")]
    Inconsistent { path: PathBuf, detail: String },
    #[error("{path}: {detail}")]
    Signature { path: PathBuf, detail: String },
}

/// A loaded, verified artifact.
#[derive(Clone, Debug)]
pub struct Artifact {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// Hex public key of the valid signature beside the manifest, if there is one.
    pub signer: Option<String>,
}

impl Artifact {
    /// Read `dir/manifest.json` and verify every file it lists.
    pub fn load(dir: &Path) -> Result<Artifact, ArtifactError> {
        if !dir.is_dir() {
            return Err(ArtifactError::NotFound(dir.into()));
        }
        let mpath = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&mpath).map_err(|source| {
            if source.kind() == std::io::ErrorKind::NotFound {
                ArtifactError::Missing { path: mpath.clone() }
            } else {
                ArtifactError::Io {
                    path: mpath.clone(),
                    source,
                }
            }
        })?;
        // Version first, so a newer manifest gets a version error, not a schema error.
        let raw: serde_json::Value = serde_json::from_str(&text).map_err(|e| ArtifactError::BadManifest {
            path: mpath.clone(),
            detail: e.to_string(),
        })?;
        let found = raw.get("format_version").and_then(|v| v.as_u64()).unwrap_or(0) as u32;
        if !(FORMAT_VERSION..=FORMAT_VERSION_QUANTIZED).contains(&found) {
            return Err(ArtifactError::Version {
                path: mpath,
                found,
                expected: FORMAT_VERSION_QUANTIZED,
            });
        }
        let manifest: Manifest = serde_json::from_value(raw).map_err(|e| ArtifactError::BadManifest {
            path: mpath.clone(),
            detail: e.to_string(),
        })?;
        let found = manifest.content_hash();
        if found != manifest.manifest_sha256 {
            return Err(ArtifactError::Hash {
                path: mpath.clone(),
                expected: manifest.manifest_sha256.clone(),
                found,
            });
        }
        // Bounds and internal consistency first: nothing below is sized from an unchecked field.
        check_manifest(&manifest).map_err(|detail| ArtifactError::Inconsistent {
            path: mpath.clone(),
            detail,
        })?;
        let models: std::collections::BTreeMap<&str, &ModelSpec> = manifest
            .all_models()
            .into_iter()
            .map(|(_, m)| (m.file.as_str(), m))
            .collect();
        for (name, entry) in &manifest.files {
            if name.contains('/') || name.contains('\\') || name == ".." || name == MANIFEST_FILE {
                return Err(ArtifactError::Inconsistent {
                    path: mpath.clone(),
                    detail: format!("file entry {name:?} is not a plain file name of the artifact"),
                });
            }
            let p = dir.join(name);
            let meta = std::fs::symlink_metadata(&p).map_err(|_| ArtifactError::Missing { path: p.clone() })?;
            if !meta.is_file() {
                return Err(ArtifactError::Inconsistent {
                    path: p,
                    detail: "not a regular file".into(),
                });
            }
            if meta.len() != entry.bytes {
                return Err(ArtifactError::Size {
                    path: p,
                    expected: entry.bytes,
                    found: meta.len(),
                });
            }
            let Some(spec) = models.get(name.as_str()) else {
                let found = sha256_file(&p).map_err(|source| ArtifactError::Io {
                    path: p.clone(),
                    source,
                })?;
                if found != entry.sha256 {
                    return Err(ArtifactError::Hash {
                        path: p,
                        expected: entry.sha256.clone(),
                        found,
                    });
                }
                continue;
            };
            // A model file: read once (its size is bounded above), hashed, then its own
            // declared interface compared with the manifest's.
            if entry.bytes > limits::MAX_MODEL_BYTES {
                return Err(ArtifactError::Inconsistent {
                    path: p,
                    detail: format!("{} bytes, above the limit of {}", entry.bytes, limits::MAX_MODEL_BYTES),
                });
            }
            let bytes = std::fs::read(&p).map_err(|source| ArtifactError::Io {
                path: p.clone(),
                source,
            })?;
            let found = sha256_bytes(&bytes);
            if found != entry.sha256 {
                return Err(ArtifactError::Hash {
                    path: p,
                    expected: entry.sha256.clone(),
                    found,
                });
            }
            let (inputs, outputs) =
                crate::declared::interface(&bytes).map_err(|detail| ArtifactError::Inconsistent {
                    path: p.clone(),
                    detail,
                })?;
            drop(bytes);
            for (what, listed, declared) in [("inputs", &spec.inputs, &inputs), ("outputs", &spec.outputs, &outputs)] {
                if listed != declared {
                    return Err(ArtifactError::Inconsistent {
                        path: p,
                        detail: format!(
                            "the manifest lists the {what} {}, the model declares {}",
                            show(listed),
                            show(declared)
                        ),
                    });
                }
            }
        }
        let sig_path = dir.join(crate::signature::SIGNATURE_FILE);
        let signer = crate::signature::check(dir, text.as_bytes())
            .map_err(|detail| ArtifactError::Signature { path: sig_path, detail })?;
        let a = Artifact {
            dir: dir.into(),
            manifest,
            signer,
        };
        check_shapes(&a.manifest).map_err(|detail| ArtifactError::Inconsistent {
            path: mpath.clone(),
            detail,
        })?;
        Ok(a)
    }

    /// With trusted keys given (`--trusted-key`), the artifact must be signed by one of them.
    pub fn require_trusted(&self, keys: &[String]) -> Result<(), ArtifactError> {
        if keys.is_empty() {
            return Ok(());
        }
        let path = self.dir.join(crate::signature::SIGNATURE_FILE);
        match &self.signer {
            None => Err(ArtifactError::Signature {
                path,
                detail: "unsigned artifact, and only artifacts signed by a trusted key may run".into(),
            }),
            Some(k) if !keys.contains(k) => Err(ArtifactError::Signature {
                path,
                detail: format!("signed by {k}, which is not a trusted key"),
            }),
            Some(_) => Ok(()),
        }
    }

    pub fn path_of(&self, spec: &ModelSpec) -> PathBuf {
        self.dir.join(&spec.file)
    }

    /// The embedding of `text`, or an error listing the instructions the artifact knows.
    pub fn instruction(&self, text: &str) -> Result<&[f32], String> {
        self.manifest.instruction(text)
    }
}

fn show(specs: &[TensorSpec]) -> String {
    let one = |t: &TensorSpec| {
        let dims: Vec<String> = t
            .shape
            .iter()
            .map(|d| match d {
                Dim::Fixed(n) => n.to_string(),
                Dim::Symbol(s) => s.clone(),
            })
            .collect();
        format!("{} {} [{}]", t.name, t.dtype, dims.join(", "))
    };
    format!("({})", specs.iter().map(one).collect::<Vec<_>>().join("; "))
}

/// Bounds and the manifest's internal consistency (no file is read).
fn check_manifest(m: &Manifest) -> Result<(), String> {
    use limits::*;
    use std::cmp::Ordering::{Equal, Less};
    // the target itself is an enum: an unknown one fails to parse, naming those known
    let sensor = m.target == Target::RgbdSensor;
    if sensor != m.tensors.depth.is_some() {
        return Err(format!(
            "target \"{}\" {} a sensor depth tensor ('tensors.depth')",
            m.target,
            if sensor { "needs" } else { "must not have" }
        ));
    }
    let img = &m.image;
    if img.height == 0 || img.width == 0 || img.height > MAX_IMAGE_SIDE || img.width > MAX_IMAGE_SIDE {
        return Err(format!(
            "image {}x{} is outside 1..={MAX_IMAGE_SIDE} per side",
            img.width, img.height
        ));
    }
    if img.channels != 3 {
        return Err(format!("image.channels is {}, the runtime takes RGB (3)", img.channels));
    }
    if m.history == 0 || m.history > MAX_HISTORY {
        return Err(format!("history {} is outside 1..={MAX_HISTORY}", m.history));
    }
    let a = &m.action;
    if a.dim == 0 || a.dim > MAX_ACTION_DIM {
        return Err(format!("action.dim {} is outside 1..={MAX_ACTION_DIM}", a.dim));
    }
    if [a.mean.len(), a.std.len(), a.low.len(), a.high.len()]
        .iter()
        .any(|&n| n != a.dim)
    {
        return Err(format!("action statistics and bounds must all have {} entries", a.dim));
    }
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    if !(finite(&a.mean) && finite(&a.low) && finite(&a.high)) {
        return Err("action mean and bounds must be finite".into());
    }
    if a.low
        .iter()
        .zip(&a.high)
        .any(|(l, h)| !matches!(l.partial_cmp(h), Some(Less | Equal)))
        || a.std.iter().any(|s| !(s.is_finite() && *s > 0.0))
    {
        return Err("action bounds must satisfy low <= high and std > 0".into());
    }
    if !(m.control_rate_hz > 0.0 && m.control_rate_hz <= MAX_CONTROL_RATE_HZ) {
        return Err(format!(
            "control rate {} Hz is outside (0, {MAX_CONTROL_RATE_HZ}]",
            m.control_rate_hz
        ));
    }
    if m.instruction_dim == 0 || m.instruction_dim > MAX_INSTRUCTION_DIM {
        return Err(format!(
            "instruction_dim {} is outside 1..={MAX_INSTRUCTION_DIM}",
            m.instruction_dim
        ));
    }
    if m.instructions.len() > MAX_INSTRUCTIONS {
        return Err(format!(
            "{} instructions, above the limit of {MAX_INSTRUCTIONS}",
            m.instructions.len()
        ));
    }
    for (text, e) in &m.instructions {
        if e.len() != m.instruction_dim {
            return Err(format!(
                "instruction {text:?} has a {}-d embedding, expected {}",
                e.len(),
                m.instruction_dim
            ));
        }
        if !finite(e) {
            return Err(format!("instruction {text:?} has a non-finite embedding"));
        }
    }
    if m.files.len() > MAX_FILES {
        return Err(format!(
            "{} files listed, above the limit of {MAX_FILES}",
            m.files.len()
        ));
    }
    for (role, spec) in m.all_models() {
        if !m.files.contains_key(&spec.file) {
            return Err(format!("model file {} ({role}) is not hashed in 'files'", spec.file));
        }
    }
    check_precision(m)?;
    if m.models.encoder.is_some() != m.models.temporal.is_some() {
        return Err("the streaming pair needs both 'encoder' and 'temporal'".into());
    }
    if m.models.depth.is_some() != m.models.teacher.is_some() {
        return Err("the RGB+Depth streaming pair needs both 'depth' and 'teacher'".into());
    }
    Ok(())
}

/// A low-precision artifact: format version 2, graphs for at least one backend, each backend
/// with the float32 graphs' roles and interfaces in files of its own.
fn check_precision(m: &Manifest) -> Result<(), String> {
    let need = m.required_format_version();
    if m.format_version != need {
        return Err(format!(
            "format_version {} but {} needs {need}",
            m.format_version,
            if need == FORMAT_VERSION {
                "a float32 artifact".to_string()
            } else {
                format!("an artifact with {} graphs", m.precision)
            }
        ));
    }
    let Some(q) = &m.quantization else {
        if !m.precision.is_fp32() {
            return Err(format!("a {} artifact without its 'quantization' graphs", m.precision));
        }
        return Ok(());
    };
    if m.precision.is_fp32() {
        return Err("'quantization' graphs in an artifact whose precision is fp32".into());
    }
    if q.backends().is_empty() {
        return Err(format!("a {} artifact with graphs for no backend", m.precision));
    }
    if !(q.tolerance.is_finite() && q.tolerance > 0.0) {
        return Err(format!(
            "quantization.tolerance {} is not a positive number",
            q.tolerance
        ));
    }
    if let Some(g) = q.gate_quantile {
        if !(g > 0.0 && g <= 1.0) {
            return Err(format!("quantization.gate_quantile {g} is not in (0, 1]"));
        }
    }
    let mut files: std::collections::BTreeSet<&str> = m.models.all().iter().map(|(_, s)| s.file.as_str()).collect();
    for (backend, g) in q.backends() {
        // a bf16 artifact's graphs are its float32 graphs, run with bf16 products by tract
        let bf16 = g.form == crate::manifest::GraphForm::Bf16Products;
        if bf16 != (m.precision == crate::manifest::Precision::Bf16) || (bf16 && backend != "tract") {
            return Err(format!(
                "{backend} graphs of form {} in a {} artifact (bf16 products are tract's, and a bf16 \
                 artifact's only form)",
                g.form.as_str(),
                m.precision
            ));
        }
        if bf16 {
            if g.models != m.models {
                return Err(format!(
                    "the {backend} bf16 graphs are not the artifact's float32 graphs (a bf16 artifact runs those)"
                ));
            }
            continue;
        }
        let fp32 = m.models.all();
        let low = g.models.all();
        fn roles(v: &[(&'static str, &ModelSpec)]) -> Vec<&'static str> {
            v.iter().map(|(r, _)| *r).collect()
        }
        if roles(&fp32) != roles(&low) {
            return Err(format!(
                "the {backend} {} graphs have the roles {:?}, the float32 ones {:?}",
                m.precision,
                roles(&low),
                roles(&fp32)
            ));
        }
        for ((role, a), (_, b)) in fp32.iter().zip(&low) {
            if a.inputs != b.inputs || a.outputs != b.outputs {
                return Err(format!(
                    "{} ({backend} {role}) does not have the interface of {}: {} -> {} against {} -> {}",
                    b.file,
                    a.file,
                    show(&b.inputs),
                    show(&b.outputs),
                    show(&a.inputs),
                    show(&a.outputs)
                ));
            }
            if !files.insert(b.file.as_str()) {
                return Err(format!("{} ({backend} {role}) is listed for two graphs", b.file));
            }
        }
    }
    Ok(())
}

/// The models' shapes (now known to be the files' own) against the manifest's sizes.
fn check_shapes(m: &Manifest) -> Result<(), String> {
    let t = &m.tensors;
    let (h, w) = (m.image.height as u64, m.image.width as u64);
    for (role, spec) in m.models.all() {
        // the encoder and depth models take one new frame; the others the H-frame window
        let frames = if matches!(role, "encoder" | "depth") {
            1
        } else {
            m.history as u64
        };
        for x in spec.inputs.iter().chain(&spec.outputs) {
            let n = x.name.as_str();
            let want: Vec<(u64, &str)> = if n == t.rgb || Some(n) == t.depth_heatmap.as_deref() {
                vec![
                    (frames, "history"),
                    (h, "image.height"),
                    (w, "image.width"),
                    (3, "image.channels"),
                ]
            } else if Some(n) == t.depth.as_deref() {
                vec![(frames, "history"), (h, "image.height"), (w, "image.width")]
            } else if n == t.instruction {
                vec![(m.instruction_dim as u64, "instruction_dim")]
            } else if n == t.action_mean || n == t.action_std {
                vec![(m.action.dim as u64, "action.dim")]
            } else {
                continue;
            };
            if x.shape.len() < want.len() {
                return Err(format!(
                    "{}: '{n}' has rank {}, expected at least {}",
                    spec.file,
                    x.shape.len(),
                    want.len()
                ));
            }
            let tail = &x.shape[x.shape.len() - want.len()..];
            for (d, (value, field)) in tail.iter().zip(&want) {
                if let Dim::Fixed(k) = d {
                    if k != value {
                        let shown = if *field == "history" && frames == 1 {
                            "1 (one frame)".to_string()
                        } else {
                            value.to_string()
                        };
                        return Err(format!(
                            "{field} is {shown} in the manifest but {} declares {k} in '{n}'",
                            spec.file
                        ));
                    }
                }
            }
        }
    }
    let full = &m.models.full;
    for name in [&t.rgb, &t.instruction] {
        if !full.inputs.iter().any(|x| &x.name == name) {
            return Err(format!("{} has no input '{name}'", full.file));
        }
    }
    for name in [&t.action_mean, &t.action_std] {
        if !full.outputs.iter().any(|x| &x.name == name) {
            return Err(format!("{} has no output '{name}'", full.file));
        }
    }
    Ok(())
}
