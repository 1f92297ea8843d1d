//! The RGB+Depth baseline on sensor depth (`--target rgbd-sensor`): the compiled heatmap
//! ops against the Python heatmaps, the policy against onnxruntime-Python on the golden
//! samples (every backend, both modes), streaming against full window over an episode,
//! the stdin depth framing end to end, and the errors of frames without depth.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use monolift_artifact::Artifact;
use monolift_converter::npz::read_npz;
use monolift_converter::package::{build_target, package, Deploy, PackageOptions};
use monolift_converter::proto;
use monolift_integration::{backends, python, root, trained_export};
use monolift_runtime::backend::BackendOptions;
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy, PolicyError};
use monolift_runtime::source::encode_stdin_frame;

struct Fixture {
    _dir: tempfile::TempDir,
    dir: PathBuf,
    artifact: PathBuf,
    golden: PathBuf,
}

/// The RGB+Depth variant (the teacher alone), trained a few steps, packaged for sensor depth.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().to_path_buf();
        trained_export(&dir, "rgbd");
        let joint = dir.join("joint.onnx");
        // What `monolift-compile build` picks for this export.
        let target = build_target(&proto::read_model(&joint, proto::DEFAULT_MAX_BYTES).unwrap()).unwrap();
        assert_eq!(target, Deploy::RgbdSensor);
        let artifact = dir.join("artifact");
        package(
            &joint,
            &artifact,
            &PackageOptions {
                git_commit: "test".into(),
                max_bytes: proto::DEFAULT_MAX_BYTES,
                target,
            },
        )
        .unwrap();
        Fixture {
            golden: dir.join("golden.npz"),
            _dir: d,
            dir,
            artifact,
        }
    })
}

/// Sample `s` of the golden file as frames with their sensor depth.
fn frames_of_sample(golden: &Path, s: usize) -> Vec<Frame> {
    let g = read_npz(golden).unwrap();
    let (rgb, depth) = (&g["rgb"], &g["depth"]);
    let (h, fh, fw) = (rgb.shape[1], rgb.shape[2], rgb.shape[3]);
    let (n, m) = (fh * fw * 3, fh * fw);
    let (rd, dd) = (rgb.as_u8().unwrap(), depth.as_f32().unwrap());
    (0..h)
        .map(|t| {
            let f = s * h + t;
            Frame::new(fw as u32, fh as u32, rd[f * n..(f + 1) * n].to_vec())
                .with_depth(dd[f * m..(f + 1) * m].to_vec())
        })
        .collect()
}

#[test]
fn the_artifact_verifies_with_heatmaps_equal_to_python() {
    let f = fixture();
    let m = Artifact::load(&f.artifact).unwrap().manifest;
    assert_eq!(m.target, monolift_artifact::Target::RgbdSensor);
    assert_eq!(m.tensors.depth.as_deref(), Some("depth"));
    assert!(m.depth_estimator.is_none());
    let names: Vec<&str> = m.models.full.inputs.iter().map(|i| i.name.as_str()).collect();
    assert_eq!(names, ["rgb", "depth", "instruction"]);
    let rep = monolift_converter::verify::verify(&f.artifact, &f.golden, 1e-4).unwrap();
    let heat = rep
        .checks
        .iter()
        .find(|c| c.what.starts_with("depth.onnx per frame"))
        .expect("heatmap check");
    assert_eq!(heat.max_abs_diff, 0.0, "heatmap levels differ from depth_to_heatmap");
    assert!(rep.ok, "{:?}", rep.checks);
}

#[test]
fn actions_equal_onnxruntime_python_on_the_golden_samples() {
    let f = fixture();
    let art = Artifact::load(&f.artifact).unwrap();
    let g = read_npz(&f.golden).unwrap();
    let out = Command::new(python())
        .arg(root().join("tests/py/ort_run.py"))
        .args([&f.artifact.join("rgbd.onnx"), &f.golden])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let want: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let instr = g["instruction"].as_f32().unwrap();
    for kind in backends() {
        for mode in [Mode::Full, Mode::Streaming] {
            for s in 0..g["rgb"].shape[0] {
                let mut a = art.clone();
                a.manifest
                    .instructions
                    .insert("golden".into(), instr[s * 384..(s + 1) * 384].to_vec());
                let mut p = Policy::new(&a, "golden", kind, mode, &BackendOptions::default()).unwrap();
                let mut last = None;
                for fr in frames_of_sample(&f.golden, s) {
                    last = Some(p.step(&fr).unwrap());
                }
                let last = last.unwrap();
                for (name, got) in [("teacher_action_mean", &last.mean), ("teacher_action_std", &last.std)] {
                    let w = &want[name]["data"].as_array().unwrap()[s * 4..(s + 1) * 4];
                    for (x, y) in got.iter().zip(w) {
                        assert!(
                            (*x as f64 - y.as_f64().unwrap()).abs() <= 1e-4,
                            "{kind:?} {mode:?} sample {s} {name}: {x} vs {y}"
                        );
                    }
                }
            }
        }
    }
}

/// An episode of 7 frames (more than H = 3) whose depth changes every frame.
fn episode() -> Vec<Frame> {
    (0..7u32)
        .map(|k| {
            let rgb = (0..16 * 16 * 3).map(|i| ((i * 7 + k * 31) % 251) as u8).collect();
            let depth = (0..16 * 16)
                .map(|i| {
                    if (i + k) % 37 == 0 {
                        0.0
                    } else {
                        0.4 + 0.01 * ((i * 3 + k * 5) % 97) as f32
                    }
                })
                .collect();
            Frame::new(16, 16, rgb).with_depth(depth)
        })
        .collect()
}

#[test]
fn streaming_equals_full_window_and_depth_changes_the_action() {
    let f = fixture();
    let art = Artifact::load(&f.artifact).unwrap();
    let instr = art.manifest.instructions.keys().next().unwrap().clone();
    for kind in backends() {
        let mut s = Policy::new(&art, &instr, kind, Mode::Streaming, &BackendOptions::default()).unwrap();
        let mut full = Policy::new(&art, &instr, kind, Mode::Full, &BackendOptions::default()).unwrap();
        for (t, fr) in episode().iter().enumerate() {
            let (a, b) = (s.step(fr).unwrap(), full.step(fr).unwrap());
            for (x, y) in a.mean.iter().zip(&b.mean) {
                assert!((x - y).abs() <= 1e-5, "{kind:?} step {t}: streaming {x} vs full {y}");
            }
        }
        // The policy reads the depth: the same RGB with other depth acts differently.
        let fr = &episode()[0];
        let mut flipped = fr.clone();
        flipped.depth = Some(fr.depth.as_ref().unwrap().iter().rev().copied().collect());
        let (mut p, mut q) = (
            Policy::new(&art, &instr, kind, Mode::Full, &BackendOptions::default()).unwrap(),
            Policy::new(&art, &instr, kind, Mode::Full, &BackendOptions::default()).unwrap(),
        );
        let (a, b) = (p.step(fr).unwrap(), q.step(&flipped).unwrap());
        let d = a
            .mean
            .iter()
            .zip(&b.mean)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(d > 1e-6, "{kind:?}: depth had no effect on the action");
        // A frame without depth (or of the wrong size) is refused.
        let mut p = Policy::new(&art, &instr, kind, Mode::Streaming, &BackendOptions::default()).unwrap();
        assert!(matches!(
            p.step(&Frame::new(16, 16, fr.rgb.clone())),
            Err(PolicyError::NeedsDepth)
        ));
        let mut short = fr.clone();
        short.depth = Some(vec![1.0; 10]);
        assert!(matches!(
            p.step(&short),
            Err(PolicyError::DepthSize { got: 10, want: 256 })
        ));
    }
}

fn run_stdin(art: &Path, instr: &str, input: &[u8]) -> (i32, String, String) {
    let mut child = Command::new(root().join("target/release/monolift-run"))
        .args([
            "run",
            "--artifact",
            art.to_str().unwrap(),
            "--source",
            "stdin",
            "--instruction",
            instr,
            "--rate",
            "0",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("monolift-run (cargo build --release -p monolift-runtime)");
    use std::io::Write;
    let _ = child.stdin.take().unwrap().write_all(input);
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn monolift_run_takes_depth_frames_on_stdin_and_refuses_frames_without() {
    let f = fixture();
    let art = Artifact::load(&f.artifact).unwrap();
    let instr = art.manifest.instructions.keys().next().unwrap().clone();
    let frames = episode();
    let bytes: Vec<u8> = frames.iter().flat_map(encode_stdin_frame).collect();
    assert_eq!(&bytes[..4], b"MLD1");
    let (code, out, err) = run_stdin(&f.artifact, &instr, &bytes);
    assert_eq!(code, 0, "{err}");
    // The binary's actions are the library's, un-normalised and clamped.
    let mut p = Policy::new(
        &art,
        &instr,
        monolift_runtime::backend::BackendKind::Tract,
        Mode::Streaming,
        &BackendOptions::default(),
    )
    .unwrap();
    let mut mapper = monolift_runtime::action::ActionMapper::new(
        art.manifest.action.clone(),
        monolift_runtime::action::SafeAction::Zero,
        None,
    );
    let lines: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), frames.len());
    for (fr, line) in frames.iter().zip(&lines) {
        let g = p.step(fr).unwrap();
        let want = mapper.map(Some(&g)).0.to_vec();
        for (x, y) in want.iter().zip(line["action"].as_array().unwrap()) {
            assert!((*x as f64 - y.as_f64().unwrap()).abs() <= 1e-6);
        }
    }
    // RGB-only frames: the documented error, exit code 2, the safe action first.
    let rgb_only: Vec<u8> = frames
        .iter()
        .flat_map(|fr| encode_stdin_frame(&Frame::new(16, 16, fr.rgb.clone())))
        .collect();
    let (code, out, err) = run_stdin(&f.artifact, &instr, &rgb_only);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("takes a depth image with every frame"), "{err}");
    assert_eq!(out.lines().count(), 1, "only the safe action: {out}");
    // A truncated depth plane.
    let (code, _, err) = run_stdin(&f.artifact, &instr, &bytes[..12 + 16 * 16 * 3 + 100]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("depth"), "{err}");
}

#[test]
fn an_rgbd_export_trained_on_estimated_depth_needs_its_estimator() {
    let f = fixture();
    // The same export with its config saying the heatmaps came from Depth Anything V2.
    let mut m = proto::read_model(&f.dir.join("joint.onnx"), proto::DEFAULT_MAX_BYTES).unwrap();
    let p = m
        .metadata_props
        .iter_mut()
        .find(|p| p.key == "monolift.config")
        .unwrap();
    let mut cfg: serde_json::Value = serde_json::from_str(&p.value).unwrap();
    cfg["data"]["depth_source"] = "depth-anything-v2:/weights/vits".into();
    p.value = cfg.to_string();
    let err = build_target(&m).unwrap_err().to_string();
    assert!(err.contains("--target rgbd --depth-model"), "{err}");
}

/// `data.heatmap_range`: the compiled heatmap ops put metric depth on the export's fixed
/// range, level for level as `depth.depth_to_heatmap` does; the same export compiled as if
/// per-frame differs from its golden heatmaps (so the check can fail); a depth estimator,
/// whose depth has no metres, is refused for it.
#[test]
fn a_fixed_heatmap_range_reaches_the_compiled_heatmap_ops() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let cfg = monolift_integration::tiny_toml(dir, "rgbd");
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("[data]\n", "[data]\nheatmap_range = [0.4, 1.6]\n")).unwrap();
    monolift_integration::monolift_train(&["data", "--config", cfg.to_str().unwrap()]);
    monolift_integration::export(&cfg, dir, None);
    let joint = dir.join("joint.onnx");
    let m = proto::read_model(&joint, proto::DEFAULT_MAX_BYTES).unwrap();
    let range = m
        .metadata_props
        .iter()
        .find(|p| p.key == "monolift.heatmap_range")
        .unwrap();
    assert_eq!(range.value, "[0.4, 1.6]");
    let opts = |target| PackageOptions {
        git_commit: "test".into(),
        max_bytes: proto::DEFAULT_MAX_BYTES,
        target,
    };
    let heat_diff = |artifact: &Path| {
        let rep = monolift_converter::verify::verify(artifact, &dir.join("golden.npz"), 1e-4).unwrap();
        let c = rep
            .checks
            .iter()
            .find(|c| c.what.starts_with("depth.onnx per frame"))
            .unwrap();
        (c.max_abs_diff, rep.ok)
    };
    package(&joint, &dir.join("ranged"), &opts(Deploy::RgbdSensor)).unwrap();
    assert_eq!(heat_diff(&dir.join("ranged")), (0.0, true));
    // The same export with its range metadata emptied compiles per-frame heatmaps.
    let mut per_frame = m.clone();
    for p in per_frame
        .metadata_props
        .iter_mut()
        .filter(|p| p.key == "monolift.heatmap_range")
    {
        p.value = "[]".into();
    }
    let pf = dir.join("per-frame.onnx");
    proto::write_model(&per_frame, &pf, None).unwrap();
    package(&pf, &dir.join("per-frame"), &opts(Deploy::RgbdSensor)).unwrap();
    let (diff, ok) = heat_diff(&dir.join("per-frame"));
    assert!(diff > 0.0 && !ok, "per-frame heatmaps matched the range golden: {diff}");
    let err = package(
        &joint,
        &dir.join("estimated"),
        &opts(Deploy::Rgbd {
            depth_model: dir.join("depth.onnx"),
        }),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("fixed range [0.4, 1.6] m") && err.contains("--target rgbd-sensor"),
        "{err}"
    );
}
