//! `monolift-compile quantize`: a trained tiny student through the Python calibration, the
//! int8 graphs packaged and verified, then run by the runtime on each backend this build has.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use monolift_artifact::hash::sha256_file;
use monolift_artifact::{Artifact, CalibrationMethod, GraphForm, Precision, FORMAT_VERSION_QUANTIZED};
use monolift_converter::{proto, verify};
use monolift_integration::{backends, compile, run_release, trained_export};
use monolift_runtime::backend::{BackendKind, BackendOptions};
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy, PolicyError};

fn ops(path: &Path) -> Vec<String> {
    let m = proto::read_model(path, proto::DEFAULT_MAX_BYTES).unwrap();
    m.graph.node.iter().map(|n| n.op_type.clone()).collect()
}

/// The largest |q| of the int8 weight tensors (rank >= 2: not the zero points) of a graph.
fn largest_int8_weight(path: &Path) -> i32 {
    let m = proto::read_model(path, proto::DEFAULT_MAX_BYTES).unwrap();
    let int8 = 3; // TensorProto.INT8
    let mut seen = 0;
    let mut largest = 0;
    for t in m
        .graph
        .initializer
        .iter()
        .filter(|t| t.data_type == int8 && t.dims.len() >= 2)
    {
        seen += 1;
        let q: Vec<i32> = if t.raw_data.is_empty() {
            t.int32_data.clone()
        } else {
            t.raw_data.iter().map(|&b| b as i8 as i32).collect()
        };
        largest = q.iter().fold(largest, |a, &x| a.max(x.abs()));
    }
    assert!(seen > 0, "{}: no int8 weights", path.display());
    largest
}

fn count(ops: &[String], op: &str) -> usize {
    ops.iter().filter(|o| o.as_str() == op).count()
}

/// The actions of `frames` through a policy of `art` on `kind`, streaming.
fn actions(art: &Artifact, kind: BackendKind, frames: &[Frame]) -> Result<Vec<f32>, PolicyError> {
    let mut p = Policy::new(
        art,
        "reach the red block",
        kind,
        Mode::Streaming,
        &BackendOptions::default(),
    )?;
    let mut out = Vec::new();
    for f in frames {
        out.extend(p.step(f)?.mean);
    }
    Ok(out)
}

/// `monolift-run run` of `art` on onnxruntime, frames from an empty stdin: (exit code, stderr).
fn run_on_ort(art: &Path) -> (i32, String) {
    let (code, _, err) = run_release(
        "monolift-run",
        &[
            "run",
            "--artifact",
            &s(art),
            "--backend",
            "ort",
            "--source",
            "stdin",
            "--instruction",
            "reach the red block",
        ],
    );
    (code, err)
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

/// `monolift-compile quantize FP32 -o OUT --calibration DATA --frames F --check-windows W
/// --backends B EXTRA...`: (exit code, stdout, stderr).
fn quantize_with(
    fp32: &Path,
    out: &Path,
    data: &Path,
    (frames, windows): (u32, u32),
    backends: &str,
    extra: &[&str],
) -> (i32, String, String) {
    let mut args = vec![
        "quantize".to_string(),
        s(fp32),
        "-o".into(),
        s(out),
        "--calibration".into(),
        s(data),
        "--frames".into(),
        frames.to_string(),
        "--check-windows".into(),
        windows.to_string(),
        "--backends".into(),
        backends.into(),
    ];
    args.extend(extra.iter().map(|a| a.to_string()));
    compile(&args.iter().map(|a| a.as_str()).collect::<Vec<_>>())
}

/// One tiny trained RGB-only student, packaged, for every test here: they read it (the config,
/// the data, the float32 artifact) and write what they make into their own directories.
struct Trained {
    _dir: tempfile::TempDir,
    fp32: PathBuf,
    data: PathBuf,
    toml: PathBuf,
}

fn trained() -> &'static Trained {
    static F: OnceLock<Trained> = OnceLock::new();
    F.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().to_path_buf();
        let toml = trained_export(&dir, "rgb-only");
        let fp32 = dir.join("artifact");
        let (code, out, err) = compile(&["package", &s(&dir.join("joint.onnx")), "-o", &s(&fp32)]);
        assert_eq!(code, 0, "{out}\n{err}");
        Trained {
            fp32,
            data: dir.join("tiny.hdf5"),
            toml,
            _dir: d,
        }
    })
}

#[test]
fn an_int8_artifact_is_calibrated_verified_and_runs_its_own_graphs_on_each_backend() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let t = trained();
    let (fp32, int8) = (t.fp32.clone(), dir.join("artifact-int8"));
    let data = t.data.clone();
    let have: Vec<&str> = backends().iter().map(|b| b.as_str()).collect();
    let quantize = |out: &Path, backends: &str| quantize_with(&fp32, out, &data, (24, 8), backends, &[]);
    let (code, out, err) = quantize(&int8, &have.join(","));
    assert_eq!(code, 0, "{out}\n{err}");

    let a = Artifact::load(&int8).unwrap();
    let m = &a.manifest;
    assert_eq!(
        (m.precision, m.format_version),
        (Precision::Int8, FORMAT_VERSION_QUANTIZED)
    );
    let q = m.quantization.as_ref().unwrap();
    let cal = q.calibration.as_ref().unwrap();
    // the calibration is recorded: the data's hash, ceil(24 / H) windows of H = 3 frames
    assert_eq!(cal.sha256, sha256_file(&data).unwrap());
    assert_eq!((cal.windows, cal.frames), (8, 24));
    // the default method (results/calibration-methods.md), with no percentile beside it
    assert_eq!((cal.method, cal.percentile), (CalibrationMethod::Minmax, None));
    // every backend's graphs were compared with the float32 ones, in both modes, within the tolerance
    assert_eq!(q.checks.len(), 4 * have.len(), "{:?}", q.checks);
    // gated on the 95th percentile of the windows' errors, which over 8 windows (nearest
    // rank: the 8th smallest) is the max
    assert_eq!(q.gate_quantile, Some(0.95));
    for c in &q.checks {
        assert!(verify::within(c) && c.mean_abs_diff <= c.max_abs_diff, "{c:?}");
        assert_eq!(c.quantile_abs_diff, Some(c.max_abs_diff), "{c:?}");
    }
    // each backend's graphs are in the form it runs in integer kernels
    for (name, g) in q.backends() {
        let enc = ops(&int8.join(&g.models.encoder.as_ref().unwrap().file));
        let tmp = ops(&int8.join(&g.models.temporal.as_ref().unwrap().file));
        let convs = count(&ops(&fp32.join("encoder.onnx")), "Conv");
        assert!(convs > 0);
        // symmetric per channel: some channel's largest weight is the end of the range,
        // 7 bits ([-64, 64]) for onnxruntime by default, 8 ([-127, 127]) for tract
        let want = if name == "ort" { (7, 64) } else { (8, 127) };
        assert_eq!(
            (
                g.weight_bits,
                largest_int8_weight(&int8.join(&g.models.encoder.as_ref().unwrap().file))
            ),
            want
        );
        match g.form {
            GraphForm::QOperator => {
                assert_eq!(name, "tract");
                assert_eq!(count(&enc, "QLinearConv"), convs, "every convolution in int8: {enc:?}");
                assert_eq!(count(&enc, "Conv"), 0);
                assert!(count(&tmp, "QLinearMatMul") > 0, "{tmp:?}");
            }
            GraphForm::Qdq => {
                assert_eq!(name, "ort");
                assert_eq!(count(&enc, "Conv"), convs);
                assert_eq!(count(&enc, "QLinearConv"), 0);
                assert!(
                    count(&enc, "DequantizeLinear") >= 2 * convs,
                    "weights and inputs: {enc:?}"
                );
            }
            GraphForm::Bf16Products => panic!("{name}: bf16 graphs in an int8 artifact"),
        }
    }

    // the runtime runs the int8 graphs (their actions are not the float32 ones, and within
    // the tolerance of them), on each backend
    let g = monolift_converter::npz::read_npz(&dir.join("artifact-int8.check.npz")).unwrap();
    let rgb = g["rgb"].as_u8().unwrap();
    let frame_len = 16 * 16 * 3;
    let frames: Vec<Frame> = (0..6)
        .map(|k| Frame::new(16, 16, rgb[k * frame_len..(k + 1) * frame_len].to_vec()))
        .collect();
    let reference = verify::float32_view(&a);
    for &kind in &backends() {
        let want = actions(&reference, kind, &frames).unwrap();
        let got = actions(&a, kind, &frames).unwrap();
        assert_ne!(got, want, "{kind:?} ran the float32 graphs");
        let worst = got
            .iter()
            .zip(&want)
            .enumerate()
            .map(|(k, (x, y))| (x - y).abs() * m.action.std[k % m.action.dim])
            .fold(0.0f32, f32::max);
        assert!(worst <= q.tolerance, "{kind:?}: {worst}");
    }

    // `verify` re-checks the float32 graphs against torch and the int8 ones against them
    let golden = t.fp32.with_file_name("golden.npz"); // the export's, beside the float32 artifact
    let (code, out, err) = compile(&["verify", &s(&int8), "--golden", &s(&golden)]);
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(
        out.contains("int8 tract streaming mean vs fp32") && out.contains("q95 |diff|"),
        "{out}"
    );

    // `monolift-run info` says what the artifact is: precision, graphs, calibration, the gate
    let (code, out, err) = run_release("monolift-run", &["info", "--artifact", &s(&int8)]);
    assert_eq!(code, 0, "{err}");
    for want in [
        "precision: int8 (graphs for tract q-operator, 8-bit weights",
        "calibration: minmax on 24 frames (8 windows) of tiny.hdf5",
        "the gate: q95 of the check windows <= 0.05",
        "tract  streaming mean    max ",
    ] {
        assert!(out.contains(want), "{want:?} in {out}");
    }
    let (code, out, err) = run_release("monolift-run", &["info", "--artifact", &s(&fp32)]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("precision: fp32\n"), "{out}");

    // an artifact with graphs for tract only refuses ort at load, naming both
    let only_tract = dir.join("artifact-int8-tract");
    let (code, out, err) = quantize(&only_tract, "tract");
    assert_eq!(code, 0, "{out}\n{err}");
    let t = Artifact::load(&only_tract).unwrap();
    let e = Policy::new(
        &t,
        "reach the red block",
        BackendKind::Ort,
        Mode::Streaming,
        &BackendOptions::default(),
    )
    .err()
    .expect("no int8 graphs for ort");
    assert!(matches!(e, PolicyError::Precision(_)), "{e}");
    assert!(
        e.to_string().contains("'ort'") && e.to_string().contains("for: tract"),
        "{e}"
    );
    let (code, err) = run_on_ort(&only_tract);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("no int8 graphs for backend 'ort'"), "{err}");
}

#[test]
fn quantize_refuses_bad_calibration_data_and_packages_nothing_over_the_tolerance() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let t = trained();
    let (fp32, int8) = (t.fp32.clone(), dir.join("artifact-int8"));
    let q = |data: &Path, extra: &[&str]| quantize_with(&fp32, &int8, data, (12, 4), "tract", extra);
    // frames of another size
    let big = dir.join("big.hdf5");
    monolift_integration::monolift_train(&[
        "synth",
        "--config",
        &s(&t.toml),
        "--set",
        "model.image_size=24",
        "--out",
        &s(&big),
    ]);
    let (code, _, err) = q(&big, &[]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("calibration frames are 24x24") && err.contains("takes 16x16"),
        "{err}"
    );
    // no calibration file
    let (code, _, err) = q(&dir.join("missing.hdf5"), &[]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("calibration data not found"), "{err}");
    // an int8 graph further from float32 than the tolerance: exit 3, nothing written
    let (code, _, err) = q(&t.data, &["--tolerance", "1e-9"]);
    assert_eq!(code, 3, "{err}");
    assert!(
        err.contains("nothing was written") && err.contains("q95 over 4 windows"),
        "{err}"
    );
    assert!(!int8.exists() && !dir.join("artifact-int8.check.npz").exists());
    let (code, _, err) = q(&t.data, &["--gate-quantile", "0"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--gate-quantile 0 is not in (0, 1]"), "{err}");
    let leftovers: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".quantize"))
        .collect();
    assert!(leftovers.is_empty(), "staging left behind: {leftovers:?}");
    // an int8 artifact is not quantised again
    let (code, out, err) = q(&t.data, &[]);
    assert_eq!(code, 0, "{out}\n{err}");
    let again = compile(&[
        "quantize",
        &s(&int8),
        "-o",
        &s(&dir.join("twice")),
        "--calibration",
        &s(&t.data),
    ]);
    assert_eq!(again.0, 2, "{}", again.2);
    assert!(again.2.contains("already int8"), "{}", again.2);
}

/// The gate reads a quantile of the check windows' errors: over 40 windows the 95th percentile
/// (nearest rank, the 38th smallest) leaves the 2 largest out, so a tolerance between the
/// largest quantile and the largest max packages the graphs at the default quantile and
/// refuses them at `--gate-quantile 1` (the max).
#[test]
fn the_verify_gate_is_a_quantile_of_the_windows_errors_and_1_gates_on_the_max() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let t = trained();
    let fp32 = t.fp32.clone();
    let many = dir.join("many.hdf5");
    monolift_integration::monolift_train(&[
        "synth",
        "--config",
        &s(&t.toml),
        "--set",
        "data.synthetic_episodes=6",
        "--out",
        &s(&many),
    ]);
    let q = |out: &str, extra: &[&str]| quantize_with(&fp32, &dir.join(out), &many, (24, 40), "tract", extra);
    let (code, out, err) = q("probe", &["--tolerance", "1e6"]);
    assert_eq!(code, 0, "{out}\n{err}");
    let probe = Artifact::load(&dir.join("probe")).unwrap();
    let checks = &probe.manifest.quantization.as_ref().unwrap().checks;
    assert_eq!(checks.len(), 4, "{checks:?}");
    let (mut worst_quantile, mut worst_max) = (0.0f32, 0.0f32);
    for c in checks {
        let quantile = c.quantile_abs_diff.unwrap();
        assert!(quantile > 0.0 && quantile <= c.max_abs_diff, "{c:?}");
        worst_quantile = worst_quantile.max(quantile);
        worst_max = worst_max.max(c.max_abs_diff);
    }
    assert!(worst_quantile < worst_max, "{checks:?}");
    let between = format!("{}", (worst_quantile + worst_max) / 2.0);
    let (code, out, err) = q("gated", &["--tolerance", &between]);
    assert_eq!(code, 0, "{out}\n{err}");
    let (code, _, err) = q("strict", &["--tolerance", &between, "--gate-quantile", "1"]);
    assert_eq!(code, 3, "{err}");
    assert!(err.contains("max over 40 windows"), "{err}");
    assert!(!dir.join("strict").exists());
}

#[test]
fn a_bf16_artifact_runs_its_float32_graphs_with_bf16_products_on_tract_only() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let t = trained();
    let fp32 = t.fp32.clone();
    let (data, bf16) = (t.data.clone(), dir.join("artifact-bf16"));
    let have: Vec<&str> = backends().iter().map(|b| b.as_str()).collect();
    let run = || quantize_with(&fp32, &bf16, &data, (24, 8), &have.join(","), &["--precision", "bf16"]);
    if monolift_runtime::backend::bf16_products().is_err() {
        // a machine that cannot run bf16 products cannot verify them: refused, nothing written
        let (code, _, err) = run();
        assert_eq!(code, 2, "{err}");
        assert!(err.contains("cannot run, so cannot verify, a bf16 artifact"), "{err}");
        assert!(!bf16.exists());
        eprintln!("skipped the rest: bf16 products cannot run here (no AVX-512-BF16, or our kernels off)");
        return;
    }
    let (code, out, err) = run();
    assert_eq!(code, 0, "{out}\n{err}");
    if have.contains(&"ort") {
        assert!(err.contains("graphs for tract only"), "{err}");
    }
    let a = Artifact::load(&bf16).unwrap();
    let m = &a.manifest;
    assert_eq!(
        (m.precision, m.format_version),
        (Precision::Bf16, FORMAT_VERSION_QUANTIZED)
    );
    let q = m.quantization.as_ref().unwrap();
    // nothing calibrated, no new file: tract's graphs are the float32 ones
    assert!(q.calibration.is_none() && q.ort.is_none());
    let g = q.tract.as_ref().unwrap();
    assert_eq!((g.form, g.weight_bits), (GraphForm::Bf16Products, 16));
    assert_eq!(g.models, m.models);
    assert_eq!(m.files, Artifact::load(&fp32).unwrap().manifest.files);
    // verified against float32 on tract, within bf16's tolerance but not equal to it
    assert_eq!(q.checks.len(), 4, "{:?}", q.checks);
    assert_eq!(q.tolerance, 0.01);
    for c in &q.checks {
        assert!(verify::within(c) && c.max_abs_diff > 0.0, "{c:?}");
    }
    // the runtime runs it with bf16 products: the actions move off float32's, by little
    let frames: Vec<Frame> = (0..6u8)
        .map(|i| Frame::new(16, 16, vec![i.wrapping_mul(37); 16 * 16 * 3]))
        .collect();
    let low = actions(&a, BackendKind::Tract, &frames).unwrap();
    let reference = actions(&Artifact::load(&fp32).unwrap(), BackendKind::Tract, &frames).unwrap();
    let d = low
        .iter()
        .zip(&reference)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(d > 0.0 && d < 0.01, "bf16 vs fp32 actions: max |diff| {d}");
    // onnxruntime has no bf16 kernels: refused at load, with the way out
    if have.contains(&"ort") {
        let Err(e) = actions(&a, BackendKind::Ort, &frames) else {
            panic!("ort ran a bf16 artifact")
        };
        assert!(
            matches!(e, PolicyError::Precision(_)) && e.to_string().contains("only tract runs it"),
            "{e}"
        );
    }
    // and `monolift-run` says so with exit 2, whether or not it was built with ort
    let (code, err) = run_on_ort(&bf16);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("this artifact is bf16: only tract runs it"), "{err}");
    let (code, out, err) = run_release("monolift-run", &["info", "--artifact", &s(&bf16)]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("precision: bf16 (graphs for tract bf16-products (the float32 graphs))"),
        "{out}"
    );
}

#[test]
fn ort_graphs_with_uint8_activations_are_recorded_and_verified() {
    if !backends().contains(&BackendKind::Ort) {
        eprintln!("skipped: this build or environment has no onnxruntime");
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let t = trained();
    let (fp32, int8) = (t.fp32.clone(), dir.join("artifact-int8"));
    let data = t.data.clone();
    let (code, out, err) = quantize_with(&fp32, &int8, &data, (24, 8), "ort", &["--ort-activations", "u8"]);
    assert_eq!(code, 0, "{out}\n{err}");
    let a = Artifact::load(&int8).unwrap();
    let q = a.manifest.quantization.as_ref().unwrap();
    let g = q.ort.as_ref().unwrap();
    assert_eq!(
        (g.form, g.activations),
        (GraphForm::Qdq, monolift_artifact::Activations::U8)
    );
    // every activation zero point of the encoder's QDQ graph is uint8; the weights stay int8
    let m = proto::read_model(
        &int8.join(&g.models.encoder.as_ref().unwrap().file),
        proto::DEFAULT_MAX_BYTES,
    )
    .unwrap();
    let scalar = |ty: i32| {
        m.graph
            .initializer
            .iter()
            .filter(|t| t.dims.is_empty() && t.data_type == ty)
            .count()
    };
    let (uint8, int8_type) = (2, 3); // TensorProto.UINT8, INT8
    assert!(scalar(uint8) > 0, "no uint8 zero points");
    assert!(largest_int8_weight(&int8.join(&g.models.encoder.as_ref().unwrap().file)) > 0);
    assert_eq!(scalar(int8_type), 0, "int8 activation zero points left");
    for c in &q.checks {
        assert!(verify::within(c), "{c:?}");
    }
    let text = std::fs::read_to_string(int8.join("manifest.json")).unwrap();
    assert!(text.contains("\"activations\": \"u8\""), "{text}");
    let (code, out, err) = run_release("monolift-run", &["info", "--artifact", &s(&int8)]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("ort qdq, 7-bit weights, u8 activations"), "{out}");
}
