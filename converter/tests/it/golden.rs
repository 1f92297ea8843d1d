//! Golden-file tests for the strip pass. A case is a folder under `tests/golden/`:
//! `expected.txt` (the text dump after stripping) and, where the stripped graph is
//! runnable, `samples.json` (inputs and hand-computed outputs). The graph itself is built
//! below with the builder. `UPDATE_GOLDEN=1 cargo test` rewrites the dumps.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::builder::{dump, graph_attr, kv, node, vi, DataType, G};
use monolift_converter::passes::strip::{strip, StripReport};
use monolift_converter::{package, proto, validate};
use monolift_runtime::backend::{self, BackendKind, BackendOptions};
use monolift_runtime::tensor::Tensor;
use onnx_protobuf::{FunctionProto, GraphProto, ModelProto};

fn case_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(name)
}

fn run_case(name: &str, model: ModelProto, outputs: &[&str]) -> (ModelProto, StripReport) {
    validate::validate(&model, None).expect("case graph is valid");
    let mut m = model.clone();
    let outs: Vec<String> = outputs.iter().map(|s| s.to_string()).collect();
    let rep = strip(&mut m, &outs).expect("strip");
    validate::validate(&m, None).expect("stripped graph is valid");
    let dir = case_dir(name);
    let got = dump(&m);
    let exp_path = dir.join("expected.txt");
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(&exp_path, &got).unwrap();
        // Every case's input graph doubles as a fuzzing seed.
        let seeds = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/decode_inspect_strip");
        std::fs::create_dir_all(&seeds).unwrap();
        std::fs::write(seeds.join(format!("{name}.onnx")), proto::encode(&model).unwrap()).unwrap();
    }
    let want = std::fs::read_to_string(&exp_path)
        .unwrap_or_else(|_| panic!("{} missing (UPDATE_GOLDEN=1)", exp_path.display()));
    assert_eq!(got, want, "dump of case {name} differs from {}", exp_path.display());
    let samples = dir.join("samples.json");
    if samples.exists() {
        check_samples(&m, &samples);
    }
    (m, rep)
}

/// Run the stripped model with tract on the case's inputs; compare with its outputs.
fn check_samples(m: &ModelProto, samples: &Path) {
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(samples).unwrap()).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("m.onnx");
    proto::write_model(m, &path, None).unwrap();
    let spec = package::model_spec(m, "m.onnx").unwrap();
    let mut be = backend::load(
        BackendKind::Tract,
        &path,
        &spec,
        &HashMap::new(),
        &BackendOptions::default(),
    )
    .unwrap();
    let inputs: Vec<Tensor> = spec
        .inputs
        .iter()
        .map(|i| {
            let v: Vec<f32> = serde_json::from_value(s["inputs"][&i.name].clone()).unwrap();
            Tensor::f32(vec![v.len()], v)
        })
        .collect();
    let out = be.run(inputs).unwrap();
    for (o, got) in spec.outputs.iter().zip(out) {
        let want: Vec<f32> = serde_json::from_value(s["outputs"][&o.name].clone()).unwrap();
        let d = got.max_abs_diff(&Tensor::f32(vec![want.len()], want.clone())).unwrap();
        assert!(d <= 1e-6, "output {}: {:?} vs {:?}", o.name, got.as_f32(), want);
    }
}

fn two_heads() -> G {
    G::new()
        .input("x", &[3])
        .input("y", &[3])
        .init("w", &[3], &[2.0, 2.0, 2.0])
        .init("w2", &[3], &[1.0, 1.0, 1.0])
        .node("Relu", "relu", &["x"], &["a"])
        .node("Add", "add_xy", &["x", "y"], &["b"])
        .node("Mul", "mul_w", &["a", "w"], &["out1"])
        .node("Add", "add_w2", &["b", "w2"], &["out2"])
        .output("out1", &[3])
        .output("out2", &[3])
}

#[test]
fn two_heads_keep_one() {
    let (m, rep) = run_case("two_heads", two_heads().build(), &["out1"]);
    assert_eq!(rep.removed_inputs, vec!["y"]);
    assert_eq!(rep.removed_nodes, 2);
    assert_eq!(rep.removed_initializers, 1);
    assert_eq!(rep.removed_parameters, 3);
    assert_eq!(m.graph.input.len(), 1);
}

#[test]
fn teacher_student_toy() {
    let m = G::new()
        .input("rgb", &[2])
        .input("depth", &[2])
        .init("ws", &[2], &[0.5, 0.5])
        .init("wf", &[2], &[1.0, 1.0])
        .node("Mul", "enc_rgb", &["rgb", "ws"], &["s_feat"])
        .node("Add", "student_head", &["s_feat", "ws"], &["student_out"])
        .node("Mul", "enc_depth", &["depth", "ws"], &["d_feat"])
        .node("Add", "fusion", &["s_feat", "d_feat"], &["fused"])
        .node("Mul", "teacher_head", &["fused", "wf"], &["teacher_out"])
        .output("student_out", &[2])
        .output("teacher_out", &[2])
        .build();
    let (_, rep) = run_case("teacher_student", m, &["student_out"]);
    assert_eq!(rep.removed_inputs, vec!["depth"]);
    assert_eq!(rep.removed_outputs, vec!["teacher_out"]);
}

#[test]
fn keeping_every_output_removes_only_dead_code() {
    let m = two_heads().node("Neg", "dead", &["x"], &["unused"]).build();
    let (stripped, rep) = run_case("keep_all", m.clone(), &["out1", "out2"]);
    assert_eq!(rep.removed_nodes, 1);
    // Without dead code, a full strip is the identity, byte for byte.
    let mut again = stripped.clone();
    strip(&mut again, &["out1".into(), "out2".into()]).unwrap();
    assert_eq!(proto::encode(&again).unwrap(), proto::encode(&stripped).unwrap());
}

#[test]
fn unused_domains_functions_and_value_info_go() {
    let mut f = FunctionProto::new();
    f.name = "Foo".into();
    f.domain = "com.example".into();
    f.input = vec!["i".into()];
    f.output = vec!["o".into()];
    f.node.push(node("Neg", "neg", &["i"], &["o"]));
    let mut custom = node("Foo", "custom", &["x"], &["c"]);
    custom.domain = "com.example".into();
    let mut m = G::new()
        .opset("com.example", 1)
        .input("x", &[3])
        .node("Relu", "relu", &["x"], &["r"])
        .push_node(custom)
        .value_info("r", &[3])
        .value_info("c", &[3])
        .output("r", &[3])
        .output("c", &[3])
        .build();
    m.functions.push(f);
    let (_, rep) = run_case("domains_functions", m, &["r"]);
    assert_eq!(rep.removed_opsets, vec!["com.example"]);
    assert_eq!(rep.removed_functions, vec!["com.example::Foo"]);
}

#[test]
fn kept_nodes_keep_metadata_and_overload() {
    let mut relu = node("Relu", "relu", &["x"], &["r"]);
    relu.metadata_props.push(kv("source", "encoder.stem"));
    relu.overload = "v2".into();
    let m = G::new()
        .input("x", &[3])
        .push_node(relu.clone())
        .node("Neg", "neg", &["x"], &["n"])
        .output("r", &[3])
        .output("n", &[3])
        .build();
    let (s, _) = run_case("node_metadata", m, &["r"]);
    assert_eq!(s.graph.node[0], relu, "the kept node is unchanged, field for field");
}

#[test]
fn subgraph_captures_keep_their_producers() {
    let mut then_g = GraphProto::new();
    then_g.name = "then".into();
    then_g.node.push(node("Identity", "t", &["c"], &["t_out"]));
    then_g.output.push(vi("t_out", DataType::FLOAT, &[3]));
    let mut else_g = GraphProto::new();
    else_g.name = "else".into();
    else_g.node.push(node("Identity", "e", &["x"], &["e_out"]));
    else_g.output.push(vi("e_out", DataType::FLOAT, &[3]));
    let mut iff = node("If", "if", &["cond"], &["o"]);
    iff.attribute.push(graph_attr("then_branch", then_g));
    iff.attribute.push(graph_attr("else_branch", else_g));
    let mut g = G::new()
        .input("x", &[3])
        .node("Relu", "captured", &["x"], &["c"])
        .node("Neg", "dead", &["x"], &["d"])
        .push_node(iff)
        .output("o", &[3])
        .output("d", &[3])
        .build();
    g.graph.as_mut().unwrap().input.push(vi("cond", DataType::BOOL, &[]));
    let (s, _) = run_case("subgraph_capture", g, &["o"]);
    assert!(s.graph.node.iter().any(|n| n.name == "captured"));
}

#[test]
fn unknown_and_empty_outputs_are_errors() {
    let m = two_heads().build();
    let e = strip(&mut m.clone(), &["nope".into()]).unwrap_err().to_string();
    assert!(e.contains("'nope' does not exist") && e.contains("out1, out2"), "{e}");
    let e = strip(&mut m.clone(), &["x".into()]).unwrap_err().to_string();
    assert!(e.contains("leaves no computation"), "{e}");
    let e = strip(&mut m.clone(), &[]).unwrap_err().to_string();
    assert!(e.contains("leaves no computation"), "{e}");
}
