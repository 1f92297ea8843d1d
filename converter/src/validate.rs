//! Checks on an untrusted model before any pass touches it. An ONNX file is
//! attacker-controlled data: every problem is an [`Error::Invalid`] naming the node or
//! tensor, never a panic.
//!
//! Invariant established: the top-level graph is a DAG; every tensor a node reads and
//! every graph output is defined; names are single-assignment; every tensor (initializer
//! or Constant value) has non-negative dims whose element count fits in memory and data
//! of exactly that size; external data stays inside the model's directory.

use std::path::Path;

use onnx_protobuf::{ModelProto, TensorProto};

use crate::error::{Error, Result};
use crate::graph::GraphIndex;

/// Largest element count accepted for one tensor (2^40): beyond any real model, far
/// below `usize` overflow when multiplied by an element size.
pub const MAX_ELEMENTS: u64 = 1 << 40;

/// Bits per element of an ONNX `TensorProto.DataType`; `None` for unknown or string.
pub fn element_bits(data_type: i32) -> Option<u64> {
    Some(match data_type {
        1 | 6 | 12 => 32,       // FLOAT, INT32, UINT32
        2 | 3 | 9 => 8,         // UINT8, INT8, BOOL
        4 | 5 | 10 | 16 => 16,  // UINT16, INT16, FLOAT16, BFLOAT16
        7 | 11 | 13 | 14 => 64, // INT64, DOUBLE, UINT64, COMPLEX64
        15 => 128,              // COMPLEX128
        17..=20 => 8,           // FLOAT8 variants
        21..=23 => 4,           // UINT4, INT4, FLOAT4E2M1
        _ => return None,
    })
}

pub fn dtype_name(data_type: i32) -> &'static str {
    match data_type {
        1 => "float32",
        2 => "uint8",
        3 => "int8",
        4 => "uint16",
        5 => "int16",
        6 => "int32",
        7 => "int64",
        8 => "string",
        9 => "bool",
        10 => "float16",
        11 => "float64",
        12 => "uint32",
        13 => "uint64",
        14 => "complex64",
        15 => "complex128",
        16 => "bfloat16",
        17..=20 => "float8",
        21 => "uint4",
        22 => "int4",
        23 => "float4",
        _ => "unknown",
    }
}

/// Element count of `dims`, or an error for negative dims or overflow.
pub fn element_count(dims: &[i64], what: &str) -> Result<u64> {
    let mut n: u64 = 1;
    for &d in dims {
        if d < 0 {
            return Err(Error::Invalid(format!("{what}: negative dimension {d} in {dims:?}")));
        }
        n = n
            .checked_mul(d as u64)
            .filter(|&n| n <= MAX_ELEMENTS)
            .ok_or_else(|| Error::Invalid(format!("{what}: dims {dims:?} hold more than {MAX_ELEMENTS} elements")))?;
    }
    Ok(n)
}

/// Check one tensor's data against its dims. `model_dir` resolves external data.
pub fn check_tensor(t: &TensorProto, what: &str, model_dir: Option<&Path>) -> Result<u64> {
    let n = element_count(&t.dims, what)?;
    if t.data_location.value() == 1 {
        check_external(t, what, n, model_dir)?;
        return Ok(n);
    }
    if t.data_type == 8 {
        if t.string_data.len() as u64 != n {
            return Err(Error::Invalid(format!(
                "{what}: {} strings for {n} elements",
                t.string_data.len()
            )));
        }
        return Ok(n);
    }
    let bits = element_bits(t.data_type)
        .ok_or_else(|| Error::Invalid(format!("{what}: unknown data type {}", t.data_type)))?;
    let need_bytes = (n * bits).div_ceil(8);
    if !t.raw_data.is_empty() {
        if t.raw_data.len() as u64 != need_bytes {
            return Err(Error::Invalid(format!(
                "{what}: raw_data has {} bytes but dims {:?} of {} need {need_bytes}",
                t.raw_data.len(),
                t.dims,
                dtype_name(t.data_type)
            )));
        }
        return Ok(n);
    }
    // Typed fields: how many entries each element takes in which field.
    let (have, per_elem) = match t.data_type {
        1 => (t.float_data.len() as u64, 1),
        14 => (t.float_data.len() as u64, 2),
        7 => (t.int64_data.len() as u64, 1),
        11 => (t.double_data.len() as u64, 1),
        15 => (t.double_data.len() as u64, 2),
        12 | 13 => (t.uint64_data.len() as u64, 1),
        21..=23 => (t.int32_data.len() as u64 * 2, 1),
        _ => (t.int32_data.len() as u64, 1),
    };
    if have != n * per_elem && !(n == 0 && have == 0) {
        if have == 0 {
            return Err(Error::Invalid(format!(
                "{what}: dims {:?} ({n} elements) but the tensor holds no data",
                t.dims
            )));
        }
        return Err(Error::Invalid(format!(
            "{what}: {have} typed values for {n} elements of {}",
            dtype_name(t.data_type)
        )));
    }
    Ok(n)
}

fn check_external(t: &TensorProto, what: &str, n: u64, model_dir: Option<&Path>) -> Result<()> {
    let get = |k: &str| t.external_data.iter().find(|e| e.key == k).map(|e| e.value.as_str());
    let location =
        get("location").ok_or_else(|| Error::Invalid(format!("{what}: external data without a location")))?;
    let loc = Path::new(location);
    if loc.is_absolute() || location.starts_with('/') || location.starts_with('\\') {
        return Err(Error::Invalid(format!(
            "{what}: external data location {location:?} is absolute"
        )));
    }
    if loc.components().any(|c| matches!(c, std::path::Component::ParentDir)) || location.contains("..") {
        return Err(Error::Invalid(format!(
            "{what}: external data location {location:?} contains '..'"
        )));
    }
    let parse = |k: &str| -> Result<u64> {
        match get(k) {
            None => Ok(0),
            Some(v) => v
                .parse()
                .map_err(|_| Error::Invalid(format!("{what}: external data {k} {v:?} is not a number"))),
        }
    };
    let (offset, length) = (parse("offset")?, parse("length")?);
    let bits = element_bits(t.data_type)
        .ok_or_else(|| Error::Invalid(format!("{what}: unknown data type {}", t.data_type)))?;
    let need = (n * bits).div_ceil(8);
    let length = if get("length").is_some() { length } else { need };
    if length != need {
        return Err(Error::Invalid(format!(
            "{what}: external data length {length} but dims need {need} bytes"
        )));
    }
    let Some(dir) = model_dir else {
        return Err(Error::Invalid(format!(
            "{what}: external data {location:?} but the model has no directory"
        )));
    };
    let p = dir.join(loc);
    let meta = std::fs::symlink_metadata(&p)
        .map_err(|_| Error::Invalid(format!("{what}: external data file {} not found", p.display())))?;
    if meta.file_type().is_symlink() {
        return Err(Error::Invalid(format!(
            "{what}: external data file {} is a symlink",
            p.display()
        )));
    }
    let end = offset
        .checked_add(length)
        .ok_or_else(|| Error::Invalid(format!("{what}: external data offset overflows")))?;
    if end > meta.len() {
        return Err(Error::Invalid(format!(
            "{what}: external data [{offset}, {end}) points past the end of {} ({} bytes)",
            p.display(),
            meta.len()
        )));
    }
    Ok(())
}

/// Validate a whole model. `model_dir` is the directory of the file (external data).
pub fn validate(m: &ModelProto, model_dir: Option<&Path>) -> Result<()> {
    let g = m
        .graph
        .as_ref()
        .ok_or_else(|| Error::Invalid("the model has no graph".into()))?;
    let idx = GraphIndex::new(g)?;
    for (i, reads) in idx.reads.iter().enumerate() {
        for r in reads {
            if !idx.defines(r) {
                return Err(Error::Invalid(format!(
                    "node {} reads '{r}', which nothing produces",
                    idx.label(i)
                )));
            }
        }
    }
    for o in &g.output {
        if !idx.defines(&o.name) {
            return Err(Error::Invalid(format!(
                "graph output '{}' is produced by no node",
                o.name
            )));
        }
    }
    idx.topo_order()?;
    for t in &g.initializer {
        check_tensor(t, &format!("initializer '{}'", t.name), model_dir)?;
    }
    for (i, n) in g.node.iter().enumerate() {
        for a in &n.attribute {
            if let Some(t) = a.t.as_ref() {
                check_tensor(t, &format!("node {} attribute '{}'", idx.label(i), a.name), model_dir)?;
            }
        }
    }
    Ok(())
}
