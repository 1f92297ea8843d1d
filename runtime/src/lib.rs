//! monolift-runtime: runs a MonoLift edge artifact on an embedded controller.
//!
//! What this crate owns, leaf modules first:
//! - [`tensor`]: the owned tensor passed between the pieces below;
//! - [`manifest`]: the artifact's `manifest.json` schema (the converter writes it with
//!   these same types);
//! - [`artifact`]: loading and verifying an artifact (format version, sha256 of every file);
//! - [`npz`]: reading `golden.npz` samples;
//! - [`backend`]: inference behind one trait — tract (default) and ort (feature `ort`).
//!
//! It imports tract only in `backend::tract` and ort only in `backend::ort`; nothing here
//! depends on the converter.

pub mod artifact;
pub mod backend;
pub mod manifest;
pub mod npz;
pub mod tensor;
