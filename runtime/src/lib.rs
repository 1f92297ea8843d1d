//! monolift-runtime: runs a MonoLift edge artifact on an embedded controller.
//!
//! What this crate owns, leaf modules first:
//! - [`tensor`]: the owned tensor passed between the pieces below;
//! - [`manifest`]: the artifact's `manifest.json` schema (the converter writes it with
//!   these same types);
//! - [`artifact`]: loading and verifying an artifact (format version, sha256 of every file,
//!   size bounds, the models' own declared interfaces against the manifest: [`declared`]);
//! - [`signature`]: ed25519 signatures of artifacts and the trusted keys;
//! - [`npz`]: reading `golden.npz` samples;
//! - [`backend`]: inference behind one trait — tract (default) and ort (feature `ort`);
//! - `ops` (with tract): our tract ops, one per file, their AVX-512 kernels and the
//!   spinning pool they run on;
//! - [`frame`], [`source`]: frames and where they come from (images, stdin, and with the
//!   feature `camera` OpenCV video files and cameras);
//! - [`policy`]: the H-frame window (padding as in training), streaming or full-window;
//! - [`action`]: un-normalisation, clamping, sampling, the safe action;
//! - [`sink`]: JSON lines on stdout or UDP datagrams;
//! - [`control`]: the deadline-driven loop and its summary;
//! - [`bench`], [`chart`]: the RGB-only vs RGB+Depth latency table (paper Table 2) and its
//!   bar chart.
//!
//! It imports tract only in `backend::tract`, ort only in `backend::ort` and OpenCV only
//! in `camera`; nothing here depends on the converter.

pub mod action;
pub mod artifact;
pub mod backend;
pub mod bench;
#[cfg(feature = "camera")]
pub mod camera;
pub mod chart;
pub mod control;
pub mod declared;
pub mod frame;
pub mod manifest;
pub mod npz;
#[cfg(feature = "tract")]
pub mod ops;
pub mod policy;
pub mod recycle;
pub mod signature;
pub mod sink;
pub mod source;
pub mod tensor;
