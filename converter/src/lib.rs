//! monolift-converter: the compiler behind `monolift-compile`. A joint teacher+student
//! ONNX graph goes in; a small, verified, hashed student artifact comes out.
//!
//! Map of the crate (each module may import only those above it):
//! - [`error`]: the error enum and the documented exit codes;
//! - [`contract`]: tensor names and metadata keys shared with `train_py` (checked against
//!   the Python module by a test);
//! - [`proto`]: decode/encode with generated ONNX protobuf types (why these: see there);
//! - [`graph`]: a read-only index over a graph (producers, reads, topological order);
//! - [`validate`]: checks on untrusted models (cycles, dangling reads, tensor sizes,
//!   external data);
//! - [`inspect`]: the interface/ops/parameters/dependencies report;
//! - [`npz`]: reading the export's `golden.npz` samples (for `verify` and the tests);
//! - [`onnx_build`]: attributes, initialisers, value infos and nodes made by hand (the
//!   compose pass's glue and every test graph), with the generated enums;
//! - [`passes`]: the rewrites — `strip` (dead code towards chosen outputs), `split`
//!   (encoder | temporal at the boundary), `shapes` (declared shapes);
//! - [`package`]: the artifact directory and its manifest;
//! - [`verify`]: numerical check of an artifact against the export's golden samples,
//!   through the runtime crate's policy on its tract backend, and of a low-precision
//!   artifact's graphs against its float32 ones;
//! - [`quantize`]: an int8 artifact from a float32 one (a Python stage calibrates and
//!   writes the graphs; this module validates, packages and verifies them).
//!
//! All rewrites operate on the protobuf messages themselves (`onnx_protobuf` types): they
//! are the one internal form, so whatever a pass does not touch is written back as read.

pub mod contract;
pub mod error;
pub mod graph;
pub mod inspect;
pub mod npz;
pub mod onnx_build;
pub mod package;
pub mod passes;
#[cfg(feature = "verify")]
pub mod pipeline;
pub mod proto;
#[cfg(feature = "verify")]
pub mod quantize;
pub mod validate;
#[cfg(feature = "verify")]
pub mod verify;

pub use error::{Error, Result};
