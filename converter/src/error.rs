//! The converter's error type. Every variant names the file, node or tensor at fault;
//! [`Error::exit_code`] is the documented process exit code of `monolift-compile`.

use std::path::PathBuf;

/// Exit codes of `monolift-compile` (also in `--help`).
pub mod exit {
    /// Success.
    pub const OK: i32 = 0;
    /// Unexpected internal error.
    pub const INTERNAL: i32 = 1;
    /// Bad input: unreadable, oversized or invalid ONNX, unknown output, bad metadata.
    pub const BAD_INPUT: i32 = 2;
    /// Verification failed: the artifact's numbers differ from the golden outputs.
    pub const VERIFY_FAILED: i32 = 3;
    /// Writing an output failed (permissions, disk), or it would overwrite the input.
    pub const WRITE_FAILED: i32 = 4;
    /// A pipeline stage (Python environment, collect, train, export) failed.
    pub const STAGE_FAILED: i32 = 5;
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: cannot read: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: cannot write: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("{path}: {bytes} bytes is over the size cap of {cap} bytes (--max-bytes)")]
    TooLarge { path: PathBuf, bytes: u64, cap: u64 },
    #[error("{path}: not a valid ONNX protobuf: {detail}")]
    Decode { path: PathBuf, detail: String },
    #[error("invalid model: {0}")]
    Invalid(String),
    #[error("output '{name}' does not exist in the graph (graph outputs: {available})")]
    UnknownOutput { name: String, available: String },
    #[error("stripping to {outputs:?} leaves no computation (the outputs are graph inputs or initializers)")]
    EmptyResult { outputs: Vec<String> },
    #[error("cannot split at '{boundary}': {detail}")]
    Split { boundary: String, detail: String },
    #[error("model metadata '{key}': {detail}")]
    Metadata { key: String, detail: String },
    #[error("{path}: refusing to overwrite the input")]
    WouldOverwriteInput { path: PathBuf },
    #[error("verification failed: {0}")]
    Verify(String),
    #[error(transparent)]
    Artifact(#[from] monolift_artifact::ArtifactError),
    #[error(transparent)]
    Backend(#[from] monolift_runtime::backend::BackendError),
    #[error(transparent)]
    Npz(#[from] crate::npz::NpzError),
    #[error(transparent)]
    Policy(#[from] monolift_runtime::policy::PolicyError),
    #[error("stage '{stage}' failed: {detail}")]
    Stage { stage: String, detail: String },
}

impl Error {
    pub fn exit_code(&self) -> i32 {
        use monolift_artifact::ArtifactError as A;
        match self {
            Error::Write { .. } | Error::WouldOverwriteInput { .. } => exit::WRITE_FAILED,
            Error::Verify(_) => exit::VERIFY_FAILED,
            Error::Stage { .. } => exit::STAGE_FAILED,
            Error::Artifact(A::Hash { .. } | A::Size { .. }) => exit::VERIFY_FAILED,
            Error::Backend(_) | Error::Policy(monolift_runtime::policy::PolicyError::Backend(_)) => exit::INTERNAL,
            _ => exit::BAD_INPUT,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
