//! Loading an edge artifact: the manifest format version and the sha256 of every file
//! are checked before anything runs. A tampered, incomplete or mismatched artifact is
//! refused with an error naming the file.

use std::io::Read;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::manifest::{Manifest, ModelSpec, FORMAT_VERSION, MANIFEST_FILE};

#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("{0}: artifact directory not found")]
    NotFound(PathBuf),
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a valid manifest: {detail}")]
    BadManifest { path: PathBuf, detail: String },
    #[error("{path}: manifest format version {found}, this build reads {expected}")]
    Version { path: PathBuf, found: u32, expected: u32 },
    #[error("{path}: listed in the manifest but missing (incomplete artifact)")]
    Missing { path: PathBuf },
    #[error("{path}: sha256 {found} does not match the manifest's {expected} (tampered or corrupt)")]
    Hash { path: PathBuf, expected: String, found: String },
    #[error("{path}: {found} bytes, the manifest says {expected}")]
    Size { path: PathBuf, expected: u64, found: u64 },
    #[error("{path}: {detail}")]
    Inconsistent { path: PathBuf, detail: String },
}

/// A loaded, verified artifact.
#[derive(Clone, Debug)]
pub struct Artifact {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

/// sha256 of a file, hex.
pub fn sha256_file(path: &Path) -> Result<String, std::io::Error> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

pub fn sha256_bytes(b: &[u8]) -> String {
    hex(&Sha256::digest(b))
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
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
                ArtifactError::Io { path: mpath.clone(), source }
            }
        })?;
        // Version first, so a newer manifest gets a version error, not a schema error.
        let raw: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| ArtifactError::BadManifest { path: mpath.clone(), detail: e.to_string() })?;
        let found = raw.get("format_version").and_then(|v| v.as_u64()).unwrap_or(0) as u32;
        if found != FORMAT_VERSION {
            return Err(ArtifactError::Version { path: mpath, found, expected: FORMAT_VERSION });
        }
        let manifest: Manifest = serde_json::from_value(raw)
            .map_err(|e| ArtifactError::BadManifest { path: mpath.clone(), detail: e.to_string() })?;
        let found = manifest.content_hash();
        if found != manifest.manifest_sha256 {
            return Err(ArtifactError::Hash { path: mpath.clone(), expected: manifest.manifest_sha256.clone(), found });
        }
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
                return Err(ArtifactError::Inconsistent { path: p, detail: "not a regular file".into() });
            }
            if meta.len() != entry.bytes {
                return Err(ArtifactError::Size { path: p, expected: entry.bytes, found: meta.len() });
            }
            let found = sha256_file(&p).map_err(|source| ArtifactError::Io { path: p.clone(), source })?;
            if found != entry.sha256 {
                return Err(ArtifactError::Hash { path: p, expected: entry.sha256.clone(), found });
            }
        }
        let a = Artifact { dir: dir.into(), manifest };
        a.check_consistency(&mpath)?;
        Ok(a)
    }

    fn check_consistency(&self, mpath: &Path) -> Result<(), ArtifactError> {
        let m = &self.manifest;
        let bad = |detail: String| ArtifactError::Inconsistent { path: mpath.into(), detail };
        let specs = [Some(&m.models.full), m.models.encoder.as_ref(), m.models.temporal.as_ref()];
        for spec in specs.into_iter().flatten() {
            if !m.files.contains_key(&spec.file) {
                return Err(bad(format!("model file {} is not hashed in 'files'", spec.file)));
            }
        }
        if m.models.encoder.is_some() != m.models.temporal.is_some() {
            return Err(bad("the streaming pair needs both 'encoder' and 'temporal'".into()));
        }
        let a = &m.action;
        if [a.mean.len(), a.std.len(), a.low.len(), a.high.len()].iter().any(|&n| n != a.dim) {
            return Err(bad(format!("action statistics and bounds must all have {} entries", a.dim)));
        }
        if a.low.iter().zip(&a.high).any(|(l, h)| !(l <= h)) || a.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(bad("action bounds must satisfy low <= high and std > 0".into()));
        }
        if m.history == 0 || m.image.channels != 3 || !(m.control_rate_hz > 0.0) {
            return Err(bad("history must be >= 1, channels 3 and the control rate > 0".into()));
        }
        for (text, e) in &m.instructions {
            if e.len() != m.instruction_dim {
                return Err(bad(format!("instruction {text:?} has a {}-d embedding, expected {}", e.len(), m.instruction_dim)));
            }
        }
        Ok(())
    }

    pub fn path_of(&self, spec: &ModelSpec) -> PathBuf {
        self.dir.join(&spec.file)
    }

    /// The embedding of `text`, or an error listing the instructions the artifact knows.
    pub fn instruction(&self, text: &str) -> Result<&[f32], String> {
        self.manifest.instructions.get(text).map(|v| v.as_slice()).ok_or_else(|| {
            let known: Vec<_> = self.manifest.instructions.keys().map(|k| format!("{k:?}")).collect();
            if known.is_empty() {
                format!("unknown instruction {text:?}: this artifact has no instruction table")
            } else {
                format!("unknown instruction {text:?}; available: {}", known.join(", "))
            }
        })
    }
}
