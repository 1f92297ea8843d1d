//! Graph rewrites, one pass per file. Each states the invariant it establishes and
//! returns a report of what it removed or changed, for the CLI to print.

pub mod compose;
pub mod shapes;
pub mod split;
pub mod strip;
