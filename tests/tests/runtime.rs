//! Runtime conformance: one suite, run against every backend in the build (tract always;
//! ort with the feature `ort` and ORT_DYLIB_PATH, which scripts/test.sh sets). One file
//! (CONVENTIONS item 12: one integration-test binary per crate, here for the runtime); its
//! hand-made artifacts (`nan_model`) are the candidates for the shared test-graph builder.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use monolift_artifact::Artifact;
use monolift_converter::npz::read_npz;
use monolift_converter::package::{package, PackageOptions};
use monolift_converter::proto;
use monolift_integration::{backends, compile, python, root, trained_export};
use monolift_runtime::action::{ActionMapper, SafeAction};
use monolift_runtime::backend::{BackendKind, BackendOptions};
use monolift_runtime::control::{self, LoopOptions};
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy};
use monolift_runtime::sink::JsonLines;
use monolift_runtime::source::{encode_stdin_frame, FrameSource, SourceError};

/// A trained tiny artifact (so the instruction table is real), built once per test run.
struct Fixture {
    _dir: tempfile::TempDir,
    dir: PathBuf,
    artifact: PathBuf,
    golden: PathBuf,
    instruction: String,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().to_path_buf();
        trained_export(&dir, "trikd");
        let artifact = dir.join("artifact");
        package(
            &dir.join("joint.onnx"),
            &artifact,
            &PackageOptions {
                git_commit: "test".into(),
                max_bytes: proto::DEFAULT_MAX_BYTES,
                target: monolift_converter::package::Deploy::Student,
            },
        )
        .unwrap();
        Fixture {
            golden: dir.join("golden.npz"),
            instruction: "reach the red block".into(),
            _dir: d,
            dir,
            artifact,
        }
    })
}

fn frames_of_sample(golden: &Path, s: usize) -> Vec<Frame> {
    let g = read_npz(golden).unwrap();
    let rgb = &g["rgb"];
    let (h, fh, fw) = (rgb.shape[1], rgb.shape[2], rgb.shape[3]);
    let n = fh * fw * 3;
    let data = rgb.as_u8().unwrap();
    (0..h)
        .map(|t| {
            Frame::new(
                fw as u32,
                fh as u32,
                data[(s * h + t) * n..(s * h + t + 1) * n].to_vec(),
            )
        })
        .collect()
}

fn ort_python(model: &Path, golden: &Path) -> serde_json::Value {
    let out = Command::new(python())
        .arg(root().join("tests/py/ort_run.py"))
        .args([model, golden])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn actions_equal_onnxruntime_python_on_the_golden_samples() {
    let f = fixture();
    let art = Artifact::load(&f.artifact).unwrap();
    // The golden batch uses a random instruction vector; feed the same through a policy whose
    // table entry we overwrite in memory (the artifact on disk stays verified).
    let g = read_npz(&f.golden).unwrap();
    let want = ort_python(&f.artifact.join("student.onnx"), &f.golden);
    let instr = g["instruction"].as_f32().unwrap();
    // Both thread counts: tract's convolutions then run on our packed kernels split over
    // the spinning pool (AVX-512 machines), onnxruntime on its global pool.
    for kind in backends() {
        for (mode, threads) in [
            (Mode::Full, 1),
            (Mode::Streaming, 1),
            (Mode::Full, 2),
            (Mode::Streaming, 2),
        ] {
            for s in 0..g["rgb"].shape[0] {
                let mut a = art.clone();
                a.manifest
                    .instructions
                    .insert("golden".into(), instr[s * 384..(s + 1) * 384].to_vec());
                let mut p = Policy::new(&a, "golden", kind, mode, &BackendOptions::with_threads(threads)).unwrap();
                let mut out = None;
                for fr in frames_of_sample(&f.golden, s) {
                    out = Some(p.step(&fr).unwrap());
                }
                let out = out.unwrap();
                for (name, got) in [("student_action_mean", &out.mean), ("student_action_std", &out.std)] {
                    let w = &want[name]["data"].as_array().unwrap()[s * 4..(s + 1) * 4];
                    for (x, y) in got.iter().zip(w) {
                        let d = (*x as f64 - y.as_f64().unwrap()).abs();
                        assert!(
                            d <= 1e-4,
                            "{kind:?} {mode:?} {threads} thread(s) sample {s} {name}: {x} vs {y}"
                        );
                    }
                }
            }
        }
    }
    if monolift_runtime::ops::kernels::supported() {
        let n = monolift_runtime::ops::replaced_total();
        assert!(
            n > 0,
            "no convolution ran on the packed kernels: the comparison did not cover them"
        );
    }
}

#[test]
fn streaming_equals_full_window_over_an_episode() {
    let f = fixture();
    let art = Artifact::load(&f.artifact).unwrap();
    // 7 frames (more than H = 3): the padded start and the sliding window are both covered.
    let frames: Vec<Frame> = (0..7u8)
        .map(|i| {
            Frame::new(
                16,
                16,
                (0..16 * 16 * 3)
                    .map(|j| ((j as u32 * 7 + i as u32 * 31) % 256) as u8)
                    .collect(),
            )
        })
        .collect();
    for kind in backends() {
        let mut full = Policy::new(&art, &f.instruction, kind, Mode::Full, &BackendOptions::default()).unwrap();
        let mut stream = Policy::new(
            &art,
            &f.instruction,
            kind,
            Mode::Streaming,
            &BackendOptions::with_threads(2),
        )
        .unwrap();
        for (i, fr) in frames.iter().enumerate() {
            let (a, b) = (full.step(fr).unwrap(), stream.step(fr).unwrap());
            for (x, y) in a.mean.iter().zip(&b.mean).chain(a.std.iter().zip(&b.std)) {
                assert!((x - y).abs() <= 1e-5, "{kind:?} step {i}: {x} vs {y}");
            }
        }
    }
}

fn run_bin(args: &[&str], stdin: Option<Vec<u8>>) -> (i32, String, String) {
    let exe = root().join("target/release/monolift-run");
    let mut c = Command::new(&exe);
    c.args(args)
        .stdin(if stdin.is_some() { Stdio::piped() } else { Stdio::null() })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = c
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e} (cargo build --release first)", exe.display()));
    if let Some(b) = stdin {
        let mut si = child.stdin.take().unwrap();
        std::thread::spawn(move || {
            let _ = si.write_all(&b);
        });
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn frame_bytes(w: u32, h: u32, n: usize) -> Vec<u8> {
    (0..n)
        .flat_map(|i| encode_stdin_frame(&Frame::new(w, h, vec![(i * 40 % 256) as u8; (w * h * 3) as usize])))
        .collect()
}

fn backend_names() -> Vec<&'static str> {
    backends()
        .iter()
        .map(|b| if *b == BackendKind::Tract { "tract" } else { "ort" })
        .collect()
}

#[test]
fn stdin_run_emits_clamped_json_actions() {
    let f = fixture();
    let art = Artifact::load(&f.artifact).unwrap();
    for be in backend_names() {
        let (code, out, err) = run_bin(
            &[
                "run",
                "--artifact",
                f.artifact.to_str().unwrap(),
                "--source",
                "stdin",
                "--instruction",
                &f.instruction,
                "--rate",
                "0",
                "--backend",
                be,
            ],
            Some(frame_bytes(16, 16, 5)),
        );
        assert_eq!(code, 0, "{be}: {err}");
        let lines: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 5);
        for (i, l) in lines.iter().enumerate() {
            assert_eq!(l["step"].as_u64(), Some(i as u64));
            let a: Vec<f64> = l["action"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            assert_eq!(a.len(), 4);
            for (k, x) in a.iter().enumerate() {
                assert!(*x >= art.manifest.action.low[k] as f64 && *x <= art.manifest.action.high[k] as f64);
            }
        }
        assert!(err.contains("summary: 5 steps"), "{err}");
    }
}

#[test]
fn udp_sink_on_loopback() {
    let f = fixture();
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    rx.set_read_timeout(Some(std::time::Duration::from_secs(20))).unwrap();
    let addr = format!("udp:{}", rx.local_addr().unwrap());
    let (code, out, err) = run_bin(
        &[
            "run",
            "--artifact",
            f.artifact.to_str().unwrap(),
            "--source",
            "stdin",
            "--instruction",
            &f.instruction,
            "--rate",
            "0",
            "--sink",
            &addr,
        ],
        Some(frame_bytes(16, 16, 3)),
    );
    assert_eq!(code, 0, "{err}");
    assert!(out.is_empty());
    let mut buf = [0u8; 2048];
    for i in 0..3 {
        let n = rx.recv(&mut buf).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&buf[..n]).unwrap();
        assert_eq!(v["step"].as_u64(), Some(i));
    }
}

/// A fresh copy of an artifact directory, to damage.
fn copy_artifact(from: &Path, to: &Path) -> PathBuf {
    let _ = std::fs::remove_dir_all(to);
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
    to.to_path_buf()
}

#[test]
fn bad_inputs_have_their_documented_errors_and_exit_codes() {
    let f = fixture();
    let a = f.artifact.to_str().unwrap();
    let run = |args: &[&str], stdin| run_bin(&[&["run", "--rate", "0"], args].concat(), stdin);
    // Unknown instruction: lists the available ones.
    let (code, _, err) = run(
        &["--artifact", a, "--source", "stdin", "--instruction", "fly away"],
        None,
    );
    assert_eq!(code, 2);
    assert!(
        err.contains("unknown instruction \"fly away\"") && err.contains("\"reach the blue block\""),
        "{err}"
    );
    // Wrong frame size on stdin: the safe action goes out, then exit 2.
    let (code, out, err) = run(
        &["--artifact", a, "--source", "stdin", "--instruction", &f.instruction],
        Some(frame_bytes(8, 8, 1)),
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("frame 0 is 8x8, the artifact takes 16x16"), "{err}");
    assert!(out.contains("\"safe\":true"), "{out}");
    // Empty image directory, unreadable image.
    let empty = f.dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (code, _, err) = run(
        &[
            "--artifact",
            a,
            "--source",
            &format!("images:{}", empty.display()),
            "--instruction",
            &f.instruction,
        ],
        None,
    );
    assert_eq!(code, 2);
    assert!(err.contains("no png/jpg images"), "{err}");
    let bad = f.dir.join("bad_images");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("000.png"), b"not a png").unwrap();
    let (code, _, err) = run(
        &[
            "--artifact",
            a,
            "--source",
            &format!("images:{}", bad.display()),
            "--instruction",
            &f.instruction,
        ],
        None,
    );
    assert_eq!(code, 2);
    assert!(err.contains("000.png: unreadable image"), "{err}");
    // A tampered manifest (bounds widened): refused, naming it.
    let copy = copy_artifact(&f.artifact, &f.dir.join("art-manifest"));
    let mpath = copy.join("manifest.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&mpath).unwrap()).unwrap();
    v["action"]["high"] = serde_json::json!([5.0, 5.0, 5.0, 5.0]);
    std::fs::write(&mpath, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    let (code, _, err) = run(
        &[
            "--artifact",
            copy.to_str().unwrap(),
            "--source",
            "stdin",
            "--instruction",
            &f.instruction,
        ],
        None,
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("manifest.json") && err.contains("does not match"), "{err}");
    // Missing and tampered artifact files.
    for (what, damage) in [("missing", 0), ("tampered", 1)] {
        let copy = copy_artifact(&f.artifact, &f.dir.join(format!("art-{what}")));
        let target = copy.join("encoder.onnx");
        if damage == 0 {
            std::fs::remove_file(&target).unwrap();
        } else {
            let mut b = std::fs::read(&target).unwrap();
            b[100] ^= 0xff;
            std::fs::write(&target, b).unwrap();
        }
        let (code, _, err) = run(
            &[
                "--artifact",
                copy.to_str().unwrap(),
                "--source",
                "stdin",
                "--instruction",
                &f.instruction,
            ],
            None,
        );
        assert_eq!(code, 2, "{what}: {err}");
        assert!(err.contains("encoder.onnx"), "{what}: {err}");
        assert!(
            err.contains(if damage == 0 { "missing" } else { "does not match" }),
            "{what}: {err}"
        );
    }
}

/// A source that takes `delay` per frame: the deadline is overrun every step.
struct Slow {
    left: usize,
    delay: std::time::Duration,
}

impl FrameSource for Slow {
    fn next(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.left == 0 {
            return Ok(None);
        }
        self.left -= 1;
        std::thread::sleep(self.delay);
        Ok(Some(Frame::new(16, 16, vec![128; 16 * 16 * 3])))
    }
}

#[test]
fn a_slow_source_overruns_the_deadline_and_is_counted() {
    let f = fixture();
    let art = Artifact::load(&f.artifact).unwrap();
    let mut p = Policy::new(
        &art,
        &f.instruction,
        BackendKind::Tract,
        Mode::Streaming,
        &BackendOptions::default(),
    )
    .unwrap();
    let mut src = Slow {
        left: 4,
        delay: std::time::Duration::from_millis(30),
    };
    let mut sink = JsonLines::new(Vec::new());
    let mut mapper = ActionMapper::new(art.manifest.action.clone(), SafeAction::Zero, None);
    let lo = LoopOptions {
        rate_hz: Some(100.0),
        max_steps: None,
        retries: 0,
        retry_delay: Default::default(),
    };
    let (s, r) = control::run(&mut p, &mut src, &mut sink, &mut mapper, &lo);
    r.unwrap();
    assert_eq!(s.steps, 4);
    assert_eq!(s.overruns, 4, "{s:?}");
}

mod nan_model {
    //! Tiny hand-made artifacts: a policy that outputs NaN (the runtime must send the safe
    //! action), one whose outputs come std first (read by name, not position), one whose
    //! std is int64 (its own error).
    use super::*;
    use monolift_artifact::hash::sha256_bytes;
    use monolift_artifact::manifest::*;
    use monolift_converter::onnx_build;
    use onnx_protobuf::tensor_proto::DataType;
    use onnx_protobuf::*;

    fn vi(name: &str, elem: DataType, dims: &[i64]) -> ValueInfoProto {
        onnx_build::value_info_fixed(name, elem, dims)
    }

    fn node(op: &str, i: &[&str], o: &[&str]) -> NodeProto {
        onnx_build::node(op, o[0], i, o, vec![])
    }

    fn init_f32(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
        onnx_build::tensor_f32(name, dims, v)
    }

    fn init_i64(name: &str, v: &[i64]) -> TensorProto {
        onnx_build::tensor_i64(name, &[v.len() as i64], v)
    }

    #[derive(Clone, Copy, PartialEq)]
    pub enum Outputs {
        /// mean = sqrt(-(s² + 1)) = NaN, std = 1
        Nan,
        /// outputs in the order std (2), mean (0.5)
        StdFirst,
        /// mean = 0.5, std = 1 as int64
        IntStd,
    }

    pub fn artifact(dir: &Path) -> PathBuf {
        artifact_of(dir, Outputs::Nan)
    }

    pub fn artifact_of(dir: &Path, outputs: Outputs) -> PathBuf {
        let mut g = GraphProto::new();
        g.name = "nan".into();
        g.input.push(vi("rgb", DataType::UINT8, &[1, 3, 16, 16, 3]));
        g.input.push(vi("instruction", DataType::FLOAT, &[1, 384]));
        let std_elem = if outputs == Outputs::IntStd {
            DataType::INT64
        } else {
            DataType::FLOAT
        };
        if outputs == Outputs::StdFirst {
            g.output.push(vi("std", DataType::FLOAT, &[1, 4]));
            g.output.push(vi("mean", DataType::FLOAT, &[1, 4]));
        } else {
            g.output.push(vi("mean", DataType::FLOAT, &[1, 4]));
            g.output.push(vi("std", std_elem, &[1, 4]));
        }
        g.initializer.push(init_f32("one", &[1, 1], &[1.0]));
        g.initializer.push(init_f32("zero", &[1, 1], &[0.0]));
        g.initializer.push(init_f32("half", &[1, 1], &[0.5]));
        g.initializer.push(init_f32("two", &[1, 1], &[2.0]));
        g.initializer.push(init_i64("shape", &[1, 4]));
        match outputs {
            Outputs::Nan => {
                g.node.push(node("ReduceSum", &["instruction"], &["s"]));
                g.node.push(node("Mul", &["s", "s"], &["sq"]));
                g.node.push(node("Add", &["sq", "one"], &["p"]));
                g.node.push(node("Neg", &["p"], &["n"]));
                g.node.push(node("Sqrt", &["n"], &["nan"]));
                g.node.push(node("Expand", &["nan", "shape"], &["mean"]));
                g.node.push(node("Expand", &["one", "shape"], &["std"]));
            }
            // constants that still depend on the instruction (0 · Σ instruction + c): a graph
            // whose outputs hang on no input is folded away by tract
            Outputs::StdFirst | Outputs::IntStd => {
                let int_std = outputs == Outputs::IntStd;
                let (std_value, std_out) = if int_std { ("one", "std_f") } else { ("two", "std") };
                g.node.push(node("ReduceSum", &["instruction"], &["s"]));
                g.node.push(node("Mul", &["s", "zero"], &["z"]));
                g.node.push(node("Add", &["z", "half"], &["m"]));
                g.node.push(node("Add", &["z", std_value], &["d"]));
                g.node.push(node("Expand", &["m", "shape"], &["mean"]));
                g.node.push(node("Expand", &["d", "shape"], &[std_out]));
                if int_std {
                    g.node.push(onnx_build::node(
                        "Cast",
                        "std",
                        &["std_f"],
                        &["std"],
                        vec![onnx_build::attr_type("to", DataType::INT64)],
                    ));
                }
            }
        }
        let mut m = ModelProto::new();
        m.ir_version = 8;
        let mut op = OperatorSetIdProto::new();
        op.version = 17;
        m.opset_import.push(op);
        m.graph = Some(g).into();
        let bytes = m.write_to_bytes().unwrap();
        let art = dir.join(match outputs {
            Outputs::Nan => "nan-artifact",
            Outputs::StdFirst => "std-first-artifact",
            Outputs::IntStd => "int-std-artifact",
        });
        std::fs::create_dir_all(&art).unwrap();
        std::fs::write(art.join("student.onnx"), &bytes).unwrap();
        let spec = |n: &str, dt, s: &[u64]| TensorSpec {
            name: n.into(),
            dtype: dt,
            shape: s.iter().map(|&d| Dim::Fixed(d)).collect(),
        };
        use monolift_runtime::tensor::DType::*;
        let mut manifest = Manifest {
            format_version: FORMAT_VERSION,
            target: Target::Student,
            models: Models {
                full: ModelSpec {
                    file: "student.onnx".into(),
                    inputs: vec![
                        spec("rgb", Uint8, &[1, 3, 16, 16, 3]),
                        spec("instruction", Float32, &[1, 384]),
                    ],
                    outputs: {
                        let std_type = if outputs == Outputs::IntStd { Int64 } else { Float32 };
                        let (mean, std) = (spec("mean", Float32, &[1, 4]), spec("std", std_type, &[1, 4]));
                        if outputs == Outputs::StdFirst {
                            vec![std, mean]
                        } else {
                            vec![mean, std]
                        }
                    },
                    parameters: 7,
                },
                encoder: None,
                temporal: None,
                depth: None,
                teacher: None,
            },
            tensors: TensorNames {
                rgb: "rgb".into(),
                instruction: "instruction".into(),
                action_mean: "mean".into(),
                action_std: "std".into(),
                boundary: None,
                depth_heatmap: None,
                depth: None,
            },
            image: ImageSpec {
                height: 16,
                width: 16,
                channels: 3,
            },
            history: 3,
            history_padding: HistoryPadding::RepeatFirst,
            action: ActionSpec {
                dim: 4,
                mean: vec![0.0; 4],
                std: vec![1.0; 4],
                low: vec![-1.0; 4],
                high: vec![1.0; 4],
            },
            control_rate_hz: 20.0,
            instructions: [("go".to_string(), vec![0.1f32; 384])].into(),
            instruction_dim: 384,
            files: [(
                "student.onnx".to_string(),
                FileEntry {
                    sha256: sha256_bytes(&bytes),
                    bytes: bytes.len() as u64,
                },
            )]
            .into(),
            provenance: Provenance {
                config_sha256: "-".into(),
                git_commit: "-".into(),
                train_step: 0,
                variant: "test".into(),
                source_sha256: "-".into(),
                compiler: "test".into(),
            },
            depth_estimator: None,
            dataset: None,
            precision: monolift_artifact::Precision::Fp32,
            quantization: None,
            manifest_sha256: String::new(),
        };
        manifest.seal();
        std::fs::write(art.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
        art
    }
}

#[test]
fn a_nan_producing_model_never_reaches_the_controller() {
    let d = tempfile::tempdir().unwrap();
    let art = nan_model::artifact(d.path());
    for be in backend_names() {
        let (code, out, err) = run_bin(
            &[
                "run",
                "--artifact",
                art.to_str().unwrap(),
                "--source",
                "stdin",
                "--instruction",
                "go",
                "--rate",
                "0",
                "--mode",
                "full",
                "--backend",
                be,
            ],
            Some(frame_bytes(16, 16, 4)),
        );
        assert_eq!(code, 0, "{be}: {err}");
        for l in out.lines() {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            assert_eq!(v["safe"], true, "{l}");
            assert_eq!(v["action"], serde_json::json!([0.0, 0.0, 0.0, 0.0]), "{l}");
        }
        assert_eq!(out.lines().count(), 4);
        assert!(err.contains("4 non-finite"), "{be}: {err}");
    }
}

#[test]
fn the_policy_reads_its_outputs_by_the_manifests_names() {
    use monolift_runtime::policy::PolicyError;
    let d = tempfile::tempdir().unwrap();
    let swapped = Artifact::load(&nan_model::artifact_of(d.path(), nan_model::Outputs::StdFirst)).unwrap();
    let int_std = Artifact::load(&nan_model::artifact_of(d.path(), nan_model::Outputs::IntStd)).unwrap();
    for kind in backends() {
        let frame = Frame::new(16, 16, vec![7; 16 * 16 * 3]);
        let mut p = Policy::new(&swapped, "go", kind, Mode::Full, &BackendOptions::default()).unwrap();
        let g = p.step(&frame).unwrap();
        assert_eq!((g.mean, g.std), (vec![0.5; 4], vec![2.0; 4]), "{kind:?}");
        let mut p = Policy::new(&int_std, "go", kind, Mode::Full, &BackendOptions::default()).unwrap();
        let e = p.step(&frame).unwrap_err();
        assert!(matches!(e, PolicyError::OutputType { .. }), "{kind:?}: {e}");
        assert_eq!(
            e.to_string(),
            "student.onnx: output 'std' is int64, the action distribution must be float32"
        );
    }
}

#[cfg(feature = "camera")]
#[test]
fn a_video_file_through_opencv() {
    let f = fixture();
    let video = f.dir.join("clip.avi");
    // 6 frames of 40x30 MJPG: other than the artifact's 16x16, so they are resized.
    let script = format!(
        "import cv2, numpy as np\nw = cv2.VideoWriter({:?}, cv2.VideoWriter_fourcc(*'MJPG'), 20, (40, 30))\nfor i in range(6):\n    w.write(np.full((30, 40, 3), i * 40, np.uint8))\nw.release()\n",
        video.to_str().unwrap()
    );
    let out = Command::new(python()).arg("-c").arg(script).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (code, out, err) = run_bin(
        &[
            "run",
            "--artifact",
            f.artifact.to_str().unwrap(),
            "--source",
            &format!("video:{}", video.display()),
            "--instruction",
            &f.instruction,
            "--rate",
            "0",
        ],
        None,
    );
    assert_eq!(code, 0, "{err}");
    assert_eq!(out.lines().count(), 6, "{out}");
    let (code, _, err) = run_bin(
        &[
            "run",
            "--artifact",
            f.artifact.to_str().unwrap(),
            "--source",
            "video:/nonexistent.avi",
            "--instruction",
            &f.instruction,
        ],
        None,
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("/nonexistent.avi"), "{err}");
}

/// Rewrite a copy of the fixture's manifest with `edit`, fix the hashes of the files it
/// lists and re-seal it: what someone who can write the artifact can always do.
fn resealed(name: &str, edit: impl FnOnce(&mut serde_json::Value, &Path)) -> PathBuf {
    use monolift_artifact::manifest::Manifest;
    let f = fixture();
    let copy = copy_artifact(&f.artifact, &f.dir.join(format!("hostile-{name}")));
    let mpath = copy.join("manifest.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&mpath).unwrap()).unwrap();
    edit(&mut v, &copy);
    let files: Vec<String> = v["files"].as_object().unwrap().keys().cloned().collect();
    for file in files {
        if let Ok(b) = std::fs::read(copy.join(&file)) {
            v["files"][&file] =
                serde_json::json!({"sha256": monolift_artifact::hash::sha256_bytes(&b), "bytes": b.len()});
        }
    }
    let bytes = match serde_json::from_value::<Manifest>(v.clone()) {
        Ok(mut m) => {
            m.seal();
            serde_json::to_vec_pretty(&m).unwrap()
        }
        Err(_) => serde_json::to_vec_pretty(&v).unwrap(), // not even the schema: written as is
    };
    std::fs::write(&mpath, bytes).unwrap();
    copy
}

#[test]
fn hostile_artifacts_are_refused_at_load_with_exit_2() {
    let f = fixture();
    type Edit = Box<dyn FnOnce(&mut serde_json::Value, &Path)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "huge-image",
            Box::new(|v, _| {
                v["image"]["height"] = 1_000_000.into();
                v["image"]["width"] = 1_000_000.into();
            }),
            "image 1000000x1000000 is outside 1..=4096 per side",
        ),
        (
            "huge-history",
            Box::new(|v, _| v["history"] = 1_000_000_000u64.into()),
            "history 1000000000 is outside 1..=256",
        ),
        (
            "other-history",
            Box::new(|v, _| v["history"] = 4.into()),
            "history is 4 in the manifest but student.onnx declares 3 in 'rgb'",
        ),
        (
            "other-image",
            Box::new(|v, _| {
                v["image"]["height"] = 32.into();
                v["image"]["width"] = 32.into();
            }),
            "image.height is 32 in the manifest but",
        ),
        (
            "other-action-dim",
            Box::new(|v, _| {
                v["action"]["dim"] = 5.into();
                for k in ["mean", "low"] {
                    v["action"][k] = serde_json::json!([0.0, 0.0, 0.0, 0.0, 0.0]);
                }
                for k in ["std", "high"] {
                    v["action"][k] = serde_json::json!([1.0, 1.0, 1.0, 1.0, 1.0]);
                }
            }),
            "action.dim is 5 in the manifest but",
        ),
        (
            "other-instruction-dim",
            Box::new(|v, _| {
                v["instruction_dim"] = 8.into();
                for (_, e) in v["instructions"].as_object_mut().unwrap() {
                    *e = serde_json::json!(vec![0.0f32; 8]);
                }
            }),
            "instruction_dim is 8 in the manifest but",
        ),
        (
            "nan-bound",
            Box::new(|v, _| v["action"]["low"][0] = serde_json::Value::Null),
            "not a valid manifest",
        ),
        // (an untrained export packages without a table; such an artifact loads, but runs nothing)
        (
            "empty-instructions",
            Box::new(|v, _| v["instructions"] = serde_json::json!({})),
            "this artifact has no instruction table",
        ),
        (
            "lying-interface",
            Box::new(|v, _| v["models"]["full"]["inputs"][0]["shape"][1] = 7.into()),
            "the manifest lists the inputs (rgb uint8 [batch, 7,",
        ),
        (
            "swapped-model",
            Box::new(|_, dir| {
                std::fs::copy(dir.join("temporal.onnx"), dir.join("encoder.onnx"))
                    .map(|_| ())
                    .unwrap()
            }),
            "encoder.onnx: the manifest lists the inputs (rgb",
        ),
        (
            "truncated-model",
            Box::new(|_, dir| {
                let b = std::fs::read(dir.join("encoder.onnx")).unwrap();
                std::fs::write(dir.join("encoder.onnx"), &b[..b.len() / 2]).unwrap();
            }),
            "encoder.onnx: not an ONNX model",
        ),
        (
            "unhashed-model",
            Box::new(|v, _| {
                v["files"].as_object_mut().unwrap().remove("temporal.onnx");
            }),
            "model file temporal.onnx (temporal) is not hashed",
        ),
        (
            "traversal",
            Box::new(|v, _| {
                let e = v["files"]["encoder.onnx"].clone();
                v["files"]["../encoder.onnx"] = e;
            }),
            "is not a plain file name",
        ),
        (
            "unknown-target",
            Box::new(|v, _| v["target"] = "teacher".into()),
            "unknown variant `teacher`, expected one of `student`, `rgbd`, `rgbd-sensor`",
        ),
        (
            "sensor-without-depth",
            Box::new(|v, _| v["target"] = "rgbd-sensor".into()),
            "needs a sensor depth tensor",
        ),
    ];
    for (name, edit, want) in cases {
        let art = resealed(name, edit);
        for args in [
            vec![
                "run",
                "--rate",
                "0",
                "--artifact",
                art.to_str().unwrap(),
                "--source",
                "stdin",
                "--instruction",
                &f.instruction,
            ],
            vec!["info", "--artifact", art.to_str().unwrap()],
        ] {
            if name == "empty-instructions" && args[0] == "info" {
                continue;
            }
            let (code, _, err) = run_bin(&args, Some(frame_bytes(16, 16, 2)));
            assert_eq!(code, 2, "{name} ({}): {err}", args[0]);
            assert!(err.contains(want), "{name}: wanted {want:?} in: {err}");
        }
    }
    // A symlinked model file is not a regular file of the artifact.
    let art = resealed("symlink", |_, _| {});
    std::fs::rename(art.join("encoder.onnx"), f.dir.join("elsewhere.onnx")).unwrap();
    std::os::unix::fs::symlink(f.dir.join("elsewhere.onnx"), art.join("encoder.onnx")).unwrap();
    let (code, _, err) = run_bin(&["info", "--artifact", art.to_str().unwrap()], None);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("not a regular file"), "{err}");
    // And the untouched copy still loads.
    let ok = resealed("untouched", |_, _| {});
    let (code, _, err) = run_bin(&["info", "--artifact", ok.to_str().unwrap()], None);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn signed_artifacts_run_only_under_their_trusted_keys() {
    let f = fixture();
    let d = f.dir.join("signing");
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let (k1, k2) = (d.join("ops.key"), d.join("other.key"));
    for k in [&k1, &k2] {
        let (code, out, err) = compile(&["keygen", "-o", k.to_str().unwrap()]);
        assert_eq!(code, 0, "{err}");
        assert!(out.contains("public_key"), "{out}");
    }
    use std::os::unix::fs::PermissionsExt;
    assert_eq!(std::fs::metadata(&k1).unwrap().permissions().mode() & 0o777, 0o600);
    let (code, _, err) = compile(&["keygen", "-o", k1.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("not overwriting"), "{err}");
    let pub1 = std::fs::read_to_string(format!("{}.pub", k1.display()))
        .unwrap()
        .trim()
        .to_string();
    let art = d.join("artifact");
    let joint = f.dir.join("joint.onnx");
    let (code, _, err) = compile(&[
        "package",
        joint.to_str().unwrap(),
        "-o",
        art.to_str().unwrap(),
        "--sign",
        k1.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let (code, out, _) = run_bin(&["info", "--artifact", art.to_str().unwrap()], None);
    assert_eq!(code, 0);
    assert!(out.contains(&format!("signed: ed25519 key {pub1}")), "{out}");
    let run = |artifact: &Path, keys: &[String]| {
        let mut args = vec![
            "run".to_string(),
            "--rate".into(),
            "0".into(),
            "--artifact".into(),
            artifact.display().to_string(),
            "--source".into(),
            "stdin".into(),
            "--instruction".into(),
            f.instruction.clone(),
        ];
        for k in keys {
            args.extend(["--trusted-key".to_string(), k.clone()]);
        }
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        run_bin(&refs, Some(frame_bytes(16, 16, 2)))
    };
    let p1 = format!("{}.pub", k1.display());
    let p2 = format!("{}.pub", k2.display());
    // its own key (a file, or the directory of keys), no key at all: it runs
    for keys in [
        vec![p1.clone()],
        vec![p2.clone(), p1.clone()],
        vec![d.display().to_string()],
        vec![],
    ] {
        let (code, out, err) = run(&art, &keys);
        assert_eq!(code, 0, "{keys:?}: {err}");
        assert_eq!(out.lines().count(), 2, "{out}");
    }
    // another key only: refused; an unsigned artifact under a trusted key: refused
    let (code, out, err) = run(&art, std::slice::from_ref(&p2));
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains(&format!("signed by {pub1}, which is not a trusted key")) && out.is_empty(),
        "{err}"
    );
    let (code, _, err) = run(&f.artifact, std::slice::from_ref(&p1));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("unsigned artifact"), "{err}");
    // a manifest edited and re-sealed after signing: the signature no longer verifies, even untrusted
    let copy = copy_artifact(&art, &d.join("edited"));
    let mpath = copy.join("manifest.json");
    let mut m: monolift_artifact::manifest::Manifest = serde_json::from_slice(&std::fs::read(&mpath).unwrap()).unwrap();
    m.action.high = vec![5.0; m.action.dim];
    m.seal();
    std::fs::write(&mpath, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    let (code, _, err) = run(&copy, &[]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("signature.json: the signature does not match manifest.json"),
        "{err}"
    );
    // a bad key file is a clear error
    std::fs::write(d.join("bad.pub"), "not hex\n").unwrap();
    let (code, _, err) = run(&art, &[d.join("bad.pub").display().to_string()]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("--trusted-key") && err.contains("expected 64 hex digits"),
        "{err}"
    );
    let empty = d.join("no-keys");
    std::fs::create_dir_all(&empty).unwrap();
    let (code, _, err) = run(&art, &[empty.display().to_string()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("no-keys: no *.pub key files in this directory"), "{err}");
    // a secret key of the wrong size: package refuses before writing anything
    std::fs::write(d.join("short.key"), "abcd\n").unwrap();
    let out2 = d.join("never");
    let (code, _, err) = compile(&[
        "package",
        joint.to_str().unwrap(),
        "-o",
        out2.to_str().unwrap(),
        "--sign",
        d.join("short.key").to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("short.key: expected 64 hex digits") && !out2.exists(),
        "{err}"
    );
}

fn rss_kb(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// 100,000 steps of stdin frames through tract: every action finite and within bounds, and
/// the resident set flat after warm-up (sampled every 10,000 steps from step 5,000; printed for README).
#[test]
fn soak_100k_steps_flat_memory_and_bounded_actions() {
    use std::io::BufRead;
    const STEPS: usize = 100_000;
    let f = fixture();
    let art = Artifact::load(&f.artifact).unwrap();
    let (low, high) = (art.manifest.action.low.clone(), art.manifest.action.high.clone());
    let exe = root().join("target/release/monolift-run");
    let mut child = Command::new(&exe)
        .args([
            "run",
            "--artifact",
            f.artifact.to_str().unwrap(),
            "--source",
            "stdin",
            "--instruction",
            &f.instruction,
            "--rate",
            "0",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut si = child.stdin.take().unwrap();
    let writer = std::thread::spawn(move || {
        // frames that change every step (a moving bright bar), written as a camera would
        for i in 0..STEPS {
            let mut rgb = vec![40u8; 16 * 16 * 3];
            for y in 0..16 {
                let x = i % 16;
                rgb[(y * 16 + x) * 3..(y * 16 + x) * 3 + 3].copy_from_slice(&[250, 200, (i % 251) as u8]);
            }
            if si.write_all(&encode_stdin_frame(&Frame::new(16, 16, rgb))).is_err() {
                return;
            }
        }
    });
    let out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut rss = Vec::new();
    let mut n = 0usize;
    for line in out.lines() {
        let line = line.unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        let a = v["action"].as_array().unwrap();
        assert_eq!(v["safe"], serde_json::Value::Bool(false), "step {n}: {line}");
        for (k, x) in a.iter().enumerate() {
            let x = x.as_f64().unwrap();
            assert!(
                x.is_finite() && x >= low[k] as f64 && x <= high[k] as f64,
                "step {n}: {line}"
            );
        }
        n += 1;
        // mid-way between multiples of 10,000: a sample taken as the last action is read would
        // race the process's own shutdown (under load it read +544 kB there, every earlier
        // sample equal)
        if n % 10_000 == 5_000 {
            rss.push(rss_kb(pid));
        }
    }
    writer.join().unwrap();
    let status = child.wait().unwrap();
    assert!(status.success());
    assert_eq!(n, STEPS);
    eprintln!("soak: RSS (kB) every 10,000 steps from step 5,000: {rss:?}");
    // after the first sample (warm-up), the resident set moves by less than 256 kB
    let after = &rss[1..];
    let (lo, hi) = (after.iter().min().unwrap(), after.iter().max().unwrap());
    assert!(hi - lo < 256, "RSS not flat after warm-up: {rss:?}");
}
