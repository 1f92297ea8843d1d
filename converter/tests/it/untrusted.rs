//! An ONNX file is attacker-controlled data: each malformed input gives an error naming
//! the problem and exit code 2 (bad input), never a panic, and nothing is written.

use std::path::Path;
use std::process::Command;

use crate::builder::{f32_tensor, kv, G};
use monolift_converter::proto;
use onnx_protobuf::ModelProto;

fn compile(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_monolift-compile"))
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (out.status.code().unwrap_or(-1), stderr)
}

/// Run strip on `bytes`; expect exit 2 with `needle` in the message, and no output file.
fn expect_bad(dir: &Path, bytes: &[u8], needle: &str) {
    let p = dir.join("in.onnx");
    std::fs::write(&p, bytes).unwrap();
    let out = dir.join("out.onnx");
    let (code, err) = compile(&[
        "strip",
        p.to_str().unwrap(),
        "--outputs",
        "y",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "exit code for {needle:?}: {err}");
    assert!(err.contains(needle), "expected {needle:?} in: {err}");
    assert!(!out.exists(), "nothing may be written on bad input");
    let (code, err) = compile(&["inspect", p.to_str().unwrap()]);
    assert_eq!(code, 2, "inspect exit code for {needle:?}: {err}");
}

fn ok_model() -> ModelProto {
    G::new()
        .input("x", &[2])
        .init("w", &[2], &[1.0, 2.0])
        .node("Mul", "m", &["x", "w"], &["y"])
        .output("y", &[2])
        .build()
}

fn enc(m: &ModelProto) -> Vec<u8> {
    proto::encode(m).unwrap()
}

#[test]
fn garbage_and_truncated_bytes() {
    let d = tempfile::tempdir().unwrap();
    expect_bad(
        d.path(),
        b"\xff\xff\xff\xff garbage \x00\x01",
        "not a valid ONNX protobuf",
    );
    let good = enc(&ok_model());
    expect_bad(d.path(), &good[..good.len() - 7], "not a valid ONNX protobuf");
    expect_bad(d.path(), b"", "the model has no graph");
}

#[test]
fn cycle() {
    let m = G::new()
        .input("x", &[2])
        .node("Add", "a", &["x", "z"], &["y"])
        .node("Relu", "b", &["y"], &["z"])
        .output("y", &[2])
        .build();
    expect_bad(tempfile::tempdir().unwrap().path(), &enc(&m), "cycle through node");
}

#[test]
fn dangling_read() {
    let m = G::new()
        .input("x", &[2])
        .node("Add", "a", &["x", "ghost"], &["y"])
        .output("y", &[2])
        .build();
    expect_bad(
        tempfile::tempdir().unwrap().path(),
        &enc(&m),
        "reads 'ghost', which nothing produces",
    );
}

#[test]
fn raw_data_size_mismatch_and_overflowing_dims() {
    let d = tempfile::tempdir().unwrap();
    let mut m = ok_model();
    m.graph.as_mut().unwrap().initializer[0] = f32_tensor("w", &[3], &[1.0, 2.0]);
    expect_bad(
        d.path(),
        &enc(&m),
        "raw_data has 8 bytes but dims [3] of float32 need 12",
    );
    let mut m = ok_model();
    m.graph.as_mut().unwrap().initializer[0].dims = vec![i64::MAX, i64::MAX];
    expect_bad(d.path(), &enc(&m), "hold more than");
    let mut m = ok_model();
    m.graph.as_mut().unwrap().initializer[0].dims = vec![-2];
    expect_bad(d.path(), &enc(&m), "negative dimension");
}

fn external(location: &str, offset: &str, length: &str) -> ModelProto {
    let mut m = ok_model();
    let t = &mut m.graph.as_mut().unwrap().initializer[0];
    t.raw_data.clear();
    t.data_location = onnx_protobuf::tensor_proto::DataLocation::EXTERNAL.into();
    t.external_data = vec![kv("location", location), kv("offset", offset), kv("length", length)];
    m
}

#[test]
fn external_data_locations() {
    let d = tempfile::tempdir().unwrap();
    expect_bad(d.path(), &enc(&external("/etc/passwd", "0", "8")), "is absolute");
    expect_bad(d.path(), &enc(&external("../secret.bin", "0", "8")), "contains '..'");
    std::fs::write(d.path().join("weights.bin"), [0u8; 8]).unwrap();
    expect_bad(
        d.path(),
        &enc(&external("weights.bin", "4", "8")),
        "points past the end",
    );
    std::os::unix::fs::symlink(d.path().join("weights.bin"), d.path().join("link.bin")).unwrap();
    expect_bad(d.path(), &enc(&external("link.bin", "0", "8")), "is a symlink");
    // In range, a regular file: accepted.
    let p = d.path().join("in.onnx");
    std::fs::write(&p, enc(&external("weights.bin", "0", "8"))).unwrap();
    let (code, err) = compile(&["inspect", p.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn size_cap() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("in.onnx");
    std::fs::write(&p, enc(&ok_model())).unwrap();
    let (code, err) = compile(&["--max-bytes", "10", "inspect", p.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("over the size cap of 10 bytes"), "{err}");
}

#[test]
fn unknown_output_and_no_overwrite() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("in.onnx");
    std::fs::write(&p, enc(&ok_model())).unwrap();
    let (code, err) = compile(&[
        "strip",
        p.to_str().unwrap(),
        "--outputs",
        "nope",
        "-o",
        d.path().join("o.onnx").to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("'nope' does not exist"), "{err}");
    let (code, err) = compile(&[
        "strip",
        p.to_str().unwrap(),
        "--outputs",
        "y",
        "-o",
        p.to_str().unwrap(),
    ]);
    assert_eq!(code, 4, "{err}");
    assert!(err.contains("refusing to overwrite the input"), "{err}");
}

#[test]
fn round_trip_keeps_node_metadata_overload_and_unknown_fields() {
    let mut m = ok_model();
    let n = &mut m.graph.as_mut().unwrap().node[0];
    n.metadata_props.push(kv("origin", "encoder"));
    n.overload = "fast".into();
    // A field number no onnx.proto defines (yet): kept as an unknown field.
    n.special_fields.mut_unknown_fields().add_varint(9999, 42);
    m.graph.as_mut().unwrap().metadata_props.push(kv("graph", "meta"));
    m.graph.as_mut().unwrap().initializer[0]
        .metadata_props
        .push(kv("tensor", "meta"));
    let bytes = enc(&m);
    let back = proto::decode(&bytes, Path::new("mem")).unwrap();
    assert_eq!(back, m);
    assert_eq!(enc(&back), bytes, "byte-identical re-encode");
    assert!(back.graph.node[0].special_fields.unknown_fields().get(9999).is_some());
}
