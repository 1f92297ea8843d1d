//! `monolift-run bench` (Table 2) on tiny artifacts: the MonoLift student, the RGB-only
//! variant and the RGB+Depth baseline (tiny random Depth Anything V2 + heatmap + teacher);
//! the RGB+Depth streaming pair against its full window; the bench's bad inputs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use monolift_artifact::Artifact;
use monolift_converter::package::{package, PackageOptions};
use monolift_converter::proto;
use monolift_integration::{backends, monolift_train, python, root, tiny_toml};
use monolift_runtime::backend::{BackendKind, BackendOptions};
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy};

struct Fixture {
    _dir: tempfile::TempDir,
    student: PathBuf,
    rgb_only: PathBuf,
    rgbd: PathBuf,
    other_h: PathBuf,
}

fn pkg(joint: &Path, out: &Path, depth: Option<&Path>) {
    let o = PackageOptions {
        git_commit: "test".into(),
        max_bytes: proto::DEFAULT_MAX_BYTES,
        target: depth.map_or(monolift_converter::package::Deploy::Student, |d| {
            monolift_converter::package::Deploy::Rgbd {
                depth_model: d.to_path_buf(),
            }
        }),
    };
    package(joint, out, &o).unwrap();
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let p = d.path();
        // Trained a few steps so each artifact has an instruction table; the variants come
        // from one config through `--set`, as the studies make them.
        let cfg = tiny_toml(p, "trikd");
        let c = cfg.to_str().unwrap();
        monolift_train(&["data", "--config", c]);
        let (trikd, rgb, other) = (p.join("trikd"), p.join("rgb-only"), p.join("h4"));
        for (dir, sets) in [
            (&trikd, vec![]),
            (&rgb, vec!["--set", "loss.variant=rgb-only"]),
            (&other, vec!["--set", "model.history=4"]),
        ] {
            let run = dir.join("run");
            let mut args = vec!["train", "--config", c, "--out-dir", run.to_str().unwrap()];
            args.extend(&sets);
            monolift_train(&args);
            let ck = run.join("last.pt");
            let mut args = vec![
                "export",
                "--config",
                c,
                "--checkpoint",
                ck.to_str().unwrap(),
                "--out",
                dir.to_str().unwrap(),
            ];
            args.extend(&sets);
            monolift_train(&args);
        }
        let depth = p.join("depth.onnx");
        let out = Command::new(python())
            .arg(root().join("tests/py/tiny_depth.py"))
            .arg(&depth)
            .current_dir(root().join("tests/py"))
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let f = Fixture {
            student: p.join("student-art"),
            rgb_only: p.join("rgb-only-art"),
            rgbd: p.join("rgbd-art"),
            other_h: p.join("h4-art"),
            _dir: d,
        };
        pkg(&trikd.join("joint.onnx"), &f.student, None);
        pkg(&rgb.join("joint.onnx"), &f.rgb_only, None);
        pkg(&trikd.join("joint.onnx"), &f.rgbd, Some(&depth));
        pkg(&other.join("joint.onnx"), &f.other_h, None);
        f
    })
}

fn bench_bin(args: &[&str]) -> (i32, String, String) {
    let exe = root().join("target/release/monolift-run");
    let out = Command::new(&exe)
        .arg("bench")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", exe.display()));
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn onnx_count(files: &[PathBuf]) -> u64 {
    let out = Command::new(python())
        .arg(root().join("tests/py/count_params.py"))
        .args(files)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v.as_object().unwrap().values().map(|x| x.as_u64().unwrap()).sum()
}

#[test]
fn bench_writes_table2_with_parameters_counted_from_the_onnx_files() {
    let f = fixture();
    let mut runs = vec![("tract", "streaming"), ("tract", "full")];
    if backends().contains(&BackendKind::Ort) {
        runs.push(("ort", "streaming"));
    }
    for (backend, mode) in runs {
        let out = tempfile::tempdir().unwrap();
        let (code, stdout, err) = bench_bin(&[
            "--artifact",
            f.student.to_str().unwrap(),
            "--baseline",
            f.rgbd.to_str().unwrap(),
            "--rgb-only",
            f.rgb_only.to_str().unwrap(),
            "--iters",
            "4",
            "--warmup",
            "1",
            "--backend",
            backend,
            "--mode",
            mode,
            "--out",
            out.path().to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{stdout}\n{err}");
        let t: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.path().join("table2.json")).unwrap()).unwrap();
        let rows = t["rows"].as_array().unwrap();
        let names: Vec<&str> = rows.iter().map(|r| r["model"].as_str().unwrap()).collect();
        assert_eq!(names, ["MonoLift", "RGB+Depth (DA-V2 tiny-test)", "RGB-only"]);
        assert_eq!(t["iters"], 4);
        let p50 = |i: usize| rows[i]["p50_ms"].as_f64().unwrap();
        for (i, r) in rows.iter().enumerate() {
            assert!(
                p50(i) > 0.0 && r["p99_ms"].as_f64().unwrap() >= p50(i) && r["min_ms"].as_f64().unwrap() <= p50(i),
                "{r}"
            );
            let ratio = r["ratio"].as_f64().unwrap();
            assert!((ratio - p50(i) / p50(0)).abs() < 1e-9, "{r}");
        }
        // Parameters: what the step runs, recounted with the onnx package.
        let files = |dir: &Path, names: &[&str]| names.iter().map(|n| dir.join(n)).collect::<Vec<_>>();
        let (s_files, d_files) = match mode {
            "streaming" => (
                files(&f.student, &["encoder.onnx", "temporal.onnx"]),
                files(&f.rgbd, &["depth.onnx", "teacher.onnx"]),
            ),
            _ => (files(&f.student, &["student.onnx"]), files(&f.rgbd, &["rgbd.onnx"])),
        };
        assert_eq!(rows[0]["parameters"].as_u64().unwrap(), onnx_count(&s_files), "{mode}");
        assert_eq!(rows[1]["parameters"].as_u64().unwrap(), onnx_count(&d_files), "{mode}");
        // RGB-only is the same architecture: the same parameters as MonoLift.
        assert_eq!(rows[2]["parameters"], rows[0]["parameters"]);
        let md = std::fs::read_to_string(out.path().join("table2.md")).unwrap();
        assert!(
            md.contains("| MonoLift |") && md.contains("| RGB-only |") && md.contains("tiny-test"),
            "{md}"
        );
        assert_eq!(stdout, md, "stdout carries the Markdown table");
        // the runtime writes the table only; benches/table2_chart.py draws it (its own test)
        let mut written: Vec<_> = std::fs::read_dir(out.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        written.sort();
        assert_eq!(written, ["table2.json", "table2.md"]);
    }
    // The depth estimator's own count in the manifest, against the estimator graph alone.
    let a = Artifact::load(&f.rgbd).unwrap();
    let est = a.manifest.depth_estimator.as_ref().unwrap();
    assert_eq!(est.variant, "tiny-test");
    assert!(est.architecture_parameters.unwrap() >= est.parameters, "{est:?}");
}

#[test]
fn bench_bad_inputs_are_refused() {
    let f = fixture();
    let out = tempfile::tempdir().unwrap();
    let o = out.path().to_str().unwrap();
    let (s, r, h4) = (
        f.student.to_str().unwrap(),
        f.rgbd.to_str().unwrap(),
        f.other_h.to_str().unwrap(),
    );
    let (code, _, err) = bench_bin(&["--artifact", s, "--baseline", f.rgb_only.to_str().unwrap(), "--out", o]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("no depth estimator") && err.contains("--target rgbd"),
        "{err}"
    );
    let (code, _, err) = bench_bin(&["--artifact", s, "--baseline", r, "--rgb-only", h4, "--out", o]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("H = 4") && err.contains("one configuration"), "{err}");
    let (code, _, err) = bench_bin(&["--artifact", s, "--baseline", r, "--iters", "0", "--out", o]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--iters"), "{err}");
    let (code, _, err) = bench_bin(&["--artifact", r, "--baseline", r, "--out", o]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("student artifact"), "{err}");
    assert!(!out.path().join("table2.json").exists(), "nothing written on bad input");
}

#[test]
fn rgbd_streaming_pair_equals_its_full_window() {
    let f = fixture();
    let a = Artifact::load(&f.rgbd).unwrap();
    let instr = a.manifest.instructions.keys().next().unwrap().clone();
    let (w, h) = (a.manifest.image.width, a.manifest.image.height);
    // An episode of varied frames, longer than H so the window slides.
    let frames: Vec<Frame> = (0..7u32)
        .map(|k| Frame::new(w, h, (0..w * h * 3).map(|i| ((i * 7 + k * 31) % 251) as u8).collect()))
        .collect();
    for kind in backends() {
        let opts = BackendOptions::default();
        let mut s = Policy::new(&a, &instr, kind, Mode::Streaming, &opts).unwrap();
        let mut full = Policy::new(&a, &instr, kind, Mode::Full, &opts).unwrap();
        for (i, fr) in frames.iter().enumerate() {
            let (x, y) = (s.step(fr).unwrap(), full.step(fr).unwrap());
            let d = x
                .mean
                .iter()
                .zip(&y.mean)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(d <= 1e-5, "{kind:?} step {i}: streaming vs full differ by {d}");
        }
    }
}
