//! monolift-runtime: runs a MonoLift edge artifact on an embedded controller.
//!
//! The artifact format — the manifest types, hashing, signatures and the checked load — is
//! the crate `monolift_artifact`, which the converter shares; this crate runs what it loads.
//!
//! What this crate owns, leaf modules first:
//! - [`tensor`]: the owned tensor passed between the pieces below;
//! - [`backend`]: inference behind one trait — tract (default) and ort (feature `ort`);
//! - `ops` (with tract): our tract ops, one per file, and their AVX-512 kernels;
//! - [`pool`]: the spinning fork-join pool those ops run on;
//! - [`frame`], [`source`]: frames and where they come from (images, stdin, and with the
//!   feature `camera` OpenCV video files and cameras, `source::camera`);
//! - [`policy`]: the H-frame window (padding as in training), streaming or full-window;
//! - [`action`]: un-normalisation, clamping, sampling, the safe action;
//! - [`sink`]: JSON lines on stdout or UDP datagrams;
//! - [`control`]: the deadline-driven loop and its summary;
//! - `bench` (cargo feature `bench`, off in the controller's build): the RGB-only vs
//!   RGB+Depth latency table (paper Table 2) as JSON and Markdown; `benches/table2_chart.py`
//!   draws its chart.
//!
//! It imports tract only in `backend::tract`, ort only in `backend::ort` and OpenCV only
//! in `source::camera`; nothing here depends on the converter.

pub mod action;
pub mod backend;
#[cfg(feature = "bench")]
pub mod bench;
pub mod control;
pub mod frame;
#[cfg(feature = "tract")]
pub mod ops;
pub mod policy;
pub mod pool;
pub mod recycle;
pub mod sink;
pub mod source;
pub mod tensor;
