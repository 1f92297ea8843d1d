//! monolift-converter integration tests, one binary: golden strip cases, untrusted input,
//! lossless round trip.

mod builder;
mod golden;
mod untrusted;
