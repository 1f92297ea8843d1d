//! Cross-language tests: the real joint export from train_py through the compiler and
//! the runtime's loader.

use std::path::Path;
use std::process::Command;
use std::sync::OnceLock;

use monolift_artifact::Artifact;
use monolift_converter::{contract, inspect, package, proto, validate};
use monolift_integration::{compile, export, monolift_train, ort_compare, root, tiny_toml};

/// The tiny TriKD config's export with fresh weights (joint.onnx, golden.npz, ...), made once
/// for every test here and copied into DST beside DST's own tiny config: the tests write into
/// their own directories, so none sees another's files.
fn fresh_trikd_export(dst: &Path) {
    static F: OnceLock<tempfile::TempDir> = OnceLock::new();
    let f = F.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("export");
        export(&tiny_toml(d.path(), "trikd"), &out, None);
        d
    });
    for e in std::fs::read_dir(f.path().join("export")).unwrap() {
        let e = e.unwrap();
        assert!(
            e.file_type().unwrap().is_file(),
            "{:?}: the export wrote a directory",
            e.path()
        );
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    tiny_toml(dst, "trikd");
}

#[test]
fn contract_matches_python() {
    let py: serde_json::Value = serde_json::from_str(&monolift_train(&["names"])).unwrap();
    for (name, value) in contract::ALL {
        assert_eq!(
            py[name].as_str(),
            Some(*value),
            "names.py {name} differs from contract.rs"
        );
    }
    assert_eq!(py["FORMAT_VERSION"].as_u64(), Some(contract::FORMAT_VERSION as u64));
}

#[test]
fn joint_export_round_trips_losslessly() {
    let d = tempfile::tempdir().unwrap();
    fresh_trikd_export(d.path());
    let p = d.path().join("joint.onnx");
    let bytes = std::fs::read(&p).unwrap();
    let m = proto::decode(&bytes, &p).unwrap();
    let again = proto::decode(&proto::encode(&m).unwrap(), &p).unwrap();
    assert!(m == again, "decode -> encode -> decode changed the message");
    // The first re-encode may differ in bytes, not in message: rust-protobuf writes fields
    // in onnx.proto's declaration order (the exporter in field-number order) and does not
    // re-emit a scalar explicitly set to its default (e.g. an attribute `i: 0`). From then
    // on the bytes are a fixed point.
    let ours = proto::encode(&again).unwrap();
    assert!(proto::encode(&proto::decode(&ours, &p).unwrap()).unwrap() == ours);
    assert!(ours.len() <= bytes.len());
    validate::validate(&m, Some(d.path())).unwrap();
    assert!(m.functions.is_empty(), "the export emits no model-local functions");
}

#[test]
fn student_strip_split_package_verify() {
    let d = tempfile::tempdir().unwrap();
    fresh_trikd_export(d.path());
    let joint = d.path().join("joint.onnx");
    let art = d.path().join("artifact");
    let (code, out, err) = compile(&["package", joint.to_str().unwrap(), "-o", art.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(out.contains("streaming pair vs full window (mean)"), "{out}");
    let a = Artifact::load(&art).unwrap();
    let m = &a.manifest;
    assert_eq!(m.history, 3);
    assert_eq!((m.image.height, m.image.width), (16, 16));
    let student = proto::read_model(&art.join(package::STUDENT_FILE), proto::DEFAULT_MAX_BYTES).unwrap();
    let rep = inspect::inspect(&student).unwrap();
    let inputs: Vec<&str> = rep.inputs.iter().map(|i| i.name.as_str()).collect();
    assert_eq!(
        inputs,
        vec![contract::RGB, contract::INSTRUCTION],
        "no depth_heatmap input"
    );
    assert!(
        !student.graph.node.iter().any(|n| n.name.contains("/fusion/")),
        "no fusion-attention node"
    );
    // The stripped student computes exactly what the joint graph's student outputs are.
    let diffs = ort_compare(&joint, &art.join(package::STUDENT_FILE), &d.path().join("golden.npz"));
    for name in [contract::STUDENT_ACTION_MEAN, contract::STUDENT_ACTION_STD] {
        let diff = diffs[name].as_f64().unwrap();
        assert!(diff <= 1e-6, "{name}: {diff}");
    }
    // The encoder reads only rgb; the temporal part only the boundary and the instruction.
    let enc = &m.models.encoder.as_ref().unwrap().inputs;
    assert_eq!(
        enc.iter().map(|i| i.name.as_str()).collect::<Vec<_>>(),
        vec![contract::RGB]
    );
    let tmp = &m.models.temporal.as_ref().unwrap().inputs;
    assert_eq!(
        tmp.iter().map(|i| i.name.as_str()).collect::<Vec<_>>(),
        vec![contract::ENCODER_BOUNDARY, contract::INSTRUCTION]
    );
}

#[test]
fn stripping_with_every_output_changes_nothing_observable() {
    let d = tempfile::tempdir().unwrap();
    fresh_trikd_export(d.path());
    let joint = d.path().join("joint.onnx");
    let all = [
        contract::STUDENT_ACTION_MEAN,
        contract::STUDENT_ACTION_STD,
        contract::ENCODER_BOUNDARY,
        contract::TEACHER_ACTION_MEAN,
        contract::TEACHER_ACTION_STD,
    ]
    .join(",");
    let out = d.path().join("all.onnx");
    let (code, _, err) = compile(&[
        "strip",
        joint.to_str().unwrap(),
        "--outputs",
        &all,
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let diffs = ort_compare(&joint, &out, &d.path().join("golden.npz"));
    assert_eq!(diffs.as_object().unwrap().len(), 5);
    for (k, v) in diffs.as_object().unwrap() {
        assert_eq!(v.as_f64(), Some(0.0), "{k}");
    }
}

#[test]
fn rgb_only_export_has_no_teacher_to_strip_and_rgbd_has_no_student() {
    let d = tempfile::tempdir().unwrap();
    export(&tiny_toml(d.path(), "rgb-only"), d.path(), None);
    let (code, out, err) = compile(&[
        "package",
        d.path().join("joint.onnx").to_str().unwrap(),
        "-o",
        d.path().join("a").to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{out}{err}");
    let e = tempfile::tempdir().unwrap();
    export(&tiny_toml(e.path(), "rgbd"), e.path(), None);
    let (code, _, err) = compile(&[
        "package",
        e.path().join("joint.onnx").to_str().unwrap(),
        "-o",
        e.path().join("a").to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("monolift.encoder_boundary"), "{err}");
}

#[test]
fn mt15_student_is_8_5m_parameters() {
    let d = tempfile::tempdir().unwrap();
    export(&root().join("models/metaworld-mt15.toml"), d.path(), None);
    let joint = d.path().join("joint.onnx");
    let art = d.path().join("artifact");
    let t = std::time::Instant::now();
    let rep = package::package(
        &joint,
        &art,
        &package::PackageOptions {
            git_commit: "test".into(),
            max_bytes: proto::DEFAULT_MAX_BYTES,
            target: monolift_converter::package::Deploy::Student,
        },
    )
    .unwrap();
    eprintln!("package of the mt15 model: {:.2} s", t.elapsed().as_secs_f64());
    let n = rep.parameters["student"];
    // Fresh weights: the exporter merges identical tensors (all-ones norm weights) behind
    // Identity nodes, so this count is a little below the module count (8.485M).
    assert!((8_100_000..=8_900_000).contains(&n), "student parameters {n}");
    let student = proto::read_model(&art.join(package::STUDENT_FILE), proto::DEFAULT_MAX_BYTES).unwrap();
    assert!(!student.graph.input.iter().any(|i| i.name == contract::DEPTH_HEATMAP));
    assert!(
        !student.graph.node.iter().any(|n| n.name.contains("/fusion/")),
        "no fusion-attention node"
    );
    let joint_m = proto::read_model(&joint, proto::DEFAULT_MAX_BYTES).unwrap();
    assert!(
        joint_m.graph.node.iter().any(|n| n.name.contains("/fusion/")),
        "the joint graph has the fusion (the check above means something)"
    );
    let diffs = ort_compare(&joint, &art.join(package::STUDENT_FILE), &d.path().join("golden.npz"));
    assert!(
        diffs[contract::STUDENT_ACTION_MEAN].as_f64().unwrap() <= 1e-6,
        "{diffs}"
    );
}

#[test]
fn verify_fails_on_a_wrong_golden_and_refuses_a_tampered_artifact() {
    let d = tempfile::tempdir().unwrap();
    fresh_trikd_export(d.path());
    let art = d.path().join("artifact");
    let (code, _, err) = compile(&[
        "package",
        d.path().join("joint.onnx").to_str().unwrap(),
        "-o",
        art.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    // A golden from other weights (another seed): numbers differ -> exit 3 with figures.
    let other = d.path().join("other");
    let cfg = std::fs::read_to_string(tiny_toml(d.path(), "trikd"))
        .unwrap()
        .replace("device = \"cpu\"", "device = \"cpu\"\nseed = 7");
    let cfg_path = d.path().join("seed7.toml");
    std::fs::write(&cfg_path, cfg).unwrap();
    export(&cfg_path, &other, None);
    let (code, out, _) = compile(&[
        "verify",
        art.to_str().unwrap(),
        "--golden",
        other.join("golden.npz").to_str().unwrap(),
    ]);
    assert_eq!(code, 3, "{out}");
    assert!(out.contains("FAILED"), "{out}");
    // Tamper with one model file: refused before running, naming the file.
    let f = art.join(package::TEMPORAL_FILE);
    let mut b = std::fs::read(&f).unwrap();
    let last = b.len() - 1;
    b[last] ^= 1;
    std::fs::write(&f, b).unwrap();
    let (code, _, err) = compile(&["verify", art.to_str().unwrap()]);
    assert_eq!(code, 3, "{err}");
    assert!(err.contains("temporal.onnx") && err.contains("does not match"), "{err}");
    let _ = Path::new("");
}

#[test]
fn rgbd_target_composes_depth_estimator_heatmap_and_teacher() {
    let d = tempfile::tempdir().unwrap();
    fresh_trikd_export(d.path());
    let (joint, golden) = (d.path().join("joint.onnx"), d.path().join("golden.npz"));
    let refdir = d.path().join("ref");
    let out = Command::new(monolift_integration::python())
        .arg(root().join("tests/py/rgbd_reference.py"))
        .args([&joint, &golden, &refdir])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let art = d.path().join("rgbd");
    let depth = refdir.join("depth.onnx");
    let (code, stdout, err) = compile(&[
        "package",
        joint.to_str().unwrap(),
        "-o",
        art.to_str().unwrap(),
        "--target",
        "rgbd",
        "--depth-model",
        depth.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}\n{err}");
    let a = Artifact::load(&art).unwrap();
    assert_eq!(a.manifest.target, monolift_artifact::Target::Rgbd);
    let inputs: Vec<&str> = a.manifest.models.full.inputs.iter().map(|i| i.name.as_str()).collect();
    assert_eq!(
        inputs,
        vec![contract::RGB, contract::INSTRUCTION],
        "RGB in: no depth input left"
    );
    // The composed graph against the Python pipeline (torch estimator + numpy heatmap +
    // onnxruntime teacher), both under onnxruntime.
    let reference = refdir.join("reference.npz");
    let got = Command::new(monolift_integration::python())
        .arg(root().join("tests/py/ort_run.py"))
        .args([&art.join("rgbd.onnx"), &golden])
        .output()
        .unwrap();
    assert!(got.status.success(), "{}", String::from_utf8_lossy(&got.stderr));
    let got: serde_json::Value = serde_json::from_slice(&got.stdout).unwrap();
    let want = monolift_converter::npz::read_npz(&reference).unwrap();
    for name in [contract::TEACHER_ACTION_MEAN, contract::TEACHER_ACTION_STD] {
        let w = want[name].as_f32().unwrap();
        let g: Vec<f64> = got[name]["data"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let diff = w.iter().zip(&g).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
        assert!(diff <= 2e-3, "{name}: composed vs Python pipeline differ by {diff}");
    }
    // The heatmap itself: strip the composed graph to it and compare pixel by pixel.
    let heat_only = d.path().join("heat.onnx");
    let (code, _, err) = compile(&[
        "strip",
        art.join("rgbd.onnx").to_str().unwrap(),
        "--outputs",
        contract::DEPTH_HEATMAP,
        "-o",
        heat_only.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let heat = Command::new(monolift_integration::python())
        .arg(root().join("tests/py/ort_run.py"))
        .args([&heat_only, &golden])
        .output()
        .unwrap();
    assert!(heat.status.success(), "{}", String::from_utf8_lossy(&heat.stderr));
    let heat: serde_json::Value = serde_json::from_slice(&heat.stdout).unwrap();
    let hg: Vec<u8> = heat[contract::DEPTH_HEATMAP]["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as u8)
        .collect();
    let hw = want[contract::DEPTH_HEATMAP].as_u8().unwrap();
    assert_eq!(hg.len(), hw.len());
    let same = hg.iter().zip(hw).filter(|(a, b)| a == b).count() as f64 / hw.len() as f64;
    assert!(same >= 0.99, "only {:.2}% of heatmap bytes agree", 100.0 * same);
    // Bad input: no depth model.
    let (code, _, err) = compile(&[
        "package",
        joint.to_str().unwrap(),
        "-o",
        d.path().join("x").to_str().unwrap(),
        "--target",
        "rgbd",
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--depth-model"), "{err}");
}
