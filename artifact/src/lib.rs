//! monolift-artifact: the edge artifact's format, shared by the compiler (which writes it)
//! and the runtime (which runs it). Neither depends on the other for it.
//!
//! What this crate holds, leaf modules first:
//! - [`hash`]: sha256 of files and bytes, hex (the manifest's `files` and self-hash);
//! - [`manifest`]: the `manifest.json` schema — every field name exists once on the Rust
//!   side — with the closed sets it uses as enums: [`Target`], [`HistoryPadding`],
//!   [`DType`], [`Precision`], [`GraphForm`], [`CalibrationMethod`], and the graph tensor
//!   names ([`TensorNames`]); a quantised artifact's per-backend graphs ([`Quantization`]);
//! - [`declared`]: a model file's own declared interface, read with the generated ONNX
//!   protobuf types;
//! - [`signature`]: ed25519 signatures over the sealed manifest, keys and trusted keys;
//! - [`load`]: loading an artifact directory and checking it (format version, bounds, the
//!   sha256 of every file, declared interfaces against the manifest, the signature) before
//!   anything is sized from it.
//!
//! It must not run models, read frames or touch ONNX graphs beyond their declared
//! interface: those belong to the runtime and the compiler.

pub mod declared;
pub mod hash;
pub mod load;
pub mod manifest;
pub mod signature;

pub use load::{limits, Artifact, ArtifactError};
pub use manifest::{
    ActionSpec, Activations, Calibration, CalibrationMethod, DType, DatasetSource, DepthEstimator, Dim, FileEntry,
    GraphForm, HistoryPadding, ImageSpec, LowPrecisionGraphs, Manifest, ModelSpec, Models, Precision, Provenance,
    Quantization, QuantizationCheck, Target, TensorNames, TensorSpec, FORMAT_VERSION, FORMAT_VERSION_QUANTIZED,
    MANIFEST_FILE,
};
