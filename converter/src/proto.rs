//! Reading and writing ONNX files with generated protobuf types.
//!
//! Choice: the `onnx-protobuf` crate (rust-protobuf 3.4 types generated from a current
//! `onnx.proto`). Why this one of the three options:
//! - it has the newer fields (NodeProto/GraphProto/TensorProto `metadata_props`, node
//!   `overload`, model-local functions), which tract's own prost types drop;
//! - rust-protobuf keeps every field it does not know in `special_fields` and writes it
//!   back, so even a model from a newer ONNX round-trips byte for byte (prost would drop
//!   unknown fields);
//! - the code is generated ahead of time: no `protoc`, no build script. The price is the
//!   exact pin `protobuf = "=3.4.0"` that those generated files require.
//!
//! What "lossless" means here: decode -> encode -> decode gives the same message. The
//! types come from `onnx.proto3` (no field presence), so a scalar explicitly set to its
//! default (an attribute written as `i: 0`) decodes as 0 and is not re-emitted, and
//! fields are written in declaration order: the bytes of a first re-encode can differ
//! from the exporter's, the message cannot; after that the bytes are a fixed point.
//!
//! The round trip is tested on our exports and on a model carrying node metadata and
//! overloads (`tests/it/untrusted.rs`, `tests/tests/pipeline.rs` at the repo root).

use std::path::Path;

use onnx_protobuf::{Message, ModelProto};

use crate::error::{Error, Result};

/// Default cap on an input file: protobuf's own 2 GiB message limit.
pub const DEFAULT_MAX_BYTES: u64 = 2 << 30;

/// Decode a model from bytes. `path` is only for the error message.
pub fn decode(bytes: &[u8], path: &Path) -> Result<ModelProto> {
    let mut is = protobuf::CodedInputStream::from_bytes(bytes);
    // Nested graphs (If/Loop bodies) recurse; keep a bound so hostile input cannot blow
    // the stack.
    is.set_recursion_limit(64);
    let mut m = ModelProto::new();
    m.merge_from(&mut is)
        .and_then(|_| is.check_eof())
        .map_err(|e| Error::Decode {
            path: path.into(),
            detail: e.to_string(),
        })?;
    Ok(m)
}

pub fn encode(m: &ModelProto) -> Result<Vec<u8>> {
    m.write_to_bytes()
        .map_err(|e| Error::Invalid(format!("cannot encode the model: {e}")))
}

/// Read and decode `path`, refusing files over `max_bytes` before reading them.
pub fn read_model(path: &Path, max_bytes: u64) -> Result<ModelProto> {
    let meta = std::fs::metadata(path).map_err(|source| Error::Read {
        path: path.into(),
        source,
    })?;
    if meta.len() > max_bytes {
        return Err(Error::TooLarge {
            path: path.into(),
            bytes: meta.len(),
            cap: max_bytes,
        });
    }
    let bytes = std::fs::read(path).map_err(|source| Error::Read {
        path: path.into(),
        source,
    })?;
    decode(&bytes, path)
}

/// Write bytes atomically: a temporary file in the same directory, then a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let werr = |source| Error::Write {
        path: path.into(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(werr)?;
    std::fs::rename(&tmp, path).map_err(|source| {
        let _ = std::fs::remove_file(&tmp);
        Error::Write {
            path: path.into(),
            source,
        }
    })
}

/// Encode `m` and write it to `out`, never over `input`.
pub fn write_model(m: &ModelProto, out: &Path, input: Option<&Path>) -> Result<()> {
    if let Some(input) = input {
        if same_file(input, out) {
            return Err(Error::WouldOverwriteInput { path: out.into() });
        }
    }
    write_atomic(out, &encode(m)?)
}

pub fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}
