//! monolift-compile: flags -> settings -> library call -> report. Exit codes are
//! documented in `--help` (see `error::exit`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use monolift_artifact::{CalibrationMethod, Precision, Target};
use monolift_converter::error::exit;
use monolift_converter::{inspect, package, passes, pipeline, proto, quantize, validate, verify, Error};
use monolift_runtime::backend::{self, BackendKind};

const AFTER_HELP: &str = "\
Exit codes: 0 ok; 1 internal error; 2 bad input (unreadable, oversized or invalid ONNX,
unknown output, missing metadata); 3 verification failed (numbers or hashes); 4 cannot
write the output, or it would overwrite the input; 5 a pipeline stage failed.";

/// The MonoLift compiler: strips the teacher from a joint teacher+student ONNX graph,
/// splits the student for streaming, verifies it and packages a hashed edge artifact.
#[derive(Parser)]
#[command(name = "monolift-compile", version, after_help = AFTER_HELP)]
struct Cli {
    /// Refuse ONNX inputs larger than this many bytes.
    #[arg(long, global = true, default_value_t = proto::DEFAULT_MAX_BYTES)]
    max_bytes: u64,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Inputs, outputs, ops, parameters, opsets, metadata and, for every output, the graph
    /// inputs it depends on.
    Inspect {
        model: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Keep exactly what the named outputs need; report what went.
    Strip {
        model: PathBuf,
        /// Outputs to keep, comma-separated (graph outputs or typed intermediate tensors).
        #[arg(long, value_delimiter = ',', required = true)]
        outputs: Vec<String>,
        #[arg(short = 'o', long = "out")]
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Cut a student at the encoder boundary into encoder.onnx (one frame) and
    /// temporal.onnx (H frames' tokens + instruction -> action).
    Split {
        model: PathBuf,
        /// Boundary tensor (default: the model's monolift.encoder_boundary metadata).
        #[arg(long)]
        boundary: Option<String>,
        /// Outputs of the temporal part (default: the student action mean and std).
        #[arg(long, value_delimiter = ',')]
        outputs: Vec<String>,
        /// Axis of the encoder inputs that holds frames; fixed to 1 in encoder.onnx.
        #[arg(long, default_value_t = 1)]
        frame_axis: usize,
        /// Output directory for encoder.onnx and temporal.onnx.
        #[arg(short = 'o', long = "out")]
        out: PathBuf,
    },
    /// Write the edge artifact from a joint export, atomically: student.onnx, encoder.onnx,
    /// temporal.onnx, manifest.json; with --target rgbd or rgbd-sensor: rgbd.onnx (whole
    /// window), depth.onnx (one frame -> heatmap), teacher.onnx, manifest.json.
    Package {
        joint: PathBuf,
        #[arg(short = 'o', long = "out")]
        out: PathBuf,
        /// Verify against this golden.npz before finishing (default: beside the joint model).
        #[arg(long)]
        golden: Option<PathBuf>,
        /// Skip verification.
        #[arg(long)]
        no_verify: bool,
        /// `student` (MonoLift, RGB only); `rgbd` (the RGB+Depth baseline: the teacher with a
        /// depth estimator composed in front; needs --depth-model); `rgbd-sensor` (the
        /// RGB+Depth baseline on a depth sensor's metric depth, float32 metres, made into the
        /// heatmap in the graph: what the closed-loop evaluator feeds from the simulator).
        #[arg(long, value_enum, default_value_t = Target::Student)]
        target: Target,
        /// Depth-estimator ONNX for --target rgbd (image batch [N,3,S,S] -> depth [N,S,S]),
        /// e.g. from `python -m monolift_train export-depth`.
        #[arg(long)]
        depth_model: Option<PathBuf>,
        /// Sign the sealed manifest with this ed25519 secret key (`keygen`): writes
        /// OUT/signature.json, which `monolift-run --trusted-key` checks.
        #[arg(long, value_name = "KEY")]
        sign: Option<PathBuf>,
    },
    /// A new ed25519 key pair for signing artifacts: OUT (secret, mode 0600) and OUT.pub
    /// (the public key to give `monolift-run --trusted-key`). Never overwrites.
    Keygen {
        #[arg(short = 'o', long = "out")]
        out: PathBuf,
    },
    /// Run golden.npz through an artifact with tract: max |diff| <= tolerance against the
    /// torch outputs (the encoder's tokens: tolerance times their largest |value| where that
    /// is over 1), and the streaming pair equal to the full-window student. An int8
    /// artifact: those checks on its float32 graphs, then each backend's int8 graphs
    /// against them on the check windows, within the manifest's tolerance.
    Verify {
        artifact: PathBuf,
        /// Golden samples (default: ARTIFACT/../golden.npz).
        #[arg(long)]
        golden: Option<PathBuf>,
        #[arg(long, default_value_t = 1e-4)]
        tolerance: f32,
        /// An int8 artifact's check windows (default: ARTIFACT.check.npz, which quantize wrote).
        #[arg(long)]
        windows: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// An int8 artifact from a float32 student artifact: activation ranges calibrated on
    /// demonstration frames, weights per output channel, one graph per backend in the form it
    /// runs in integer kernels (ort: QDQ; tract: QLinearConv/QLinearMatMul). Each int8 graph
    /// is verified against the float32 one on windows the calibration did not see before
    /// anything is written; over --tolerance on the --gate-quantile share of them, nothing
    /// is (exit 3). `--precision bf16`: the float32 graphs, run by tract with bf16 products
    /// (AVX-512-BF16; onnxruntime has no bf16 CPU kernels), verified the same way on windows
    /// of --calibration (nothing is calibrated).
    Quantize {
        /// The float32 artifact directory (`package` wrote it).
        artifact: PathBuf,
        #[arg(short = 'o', long = "out")]
        out: PathBuf,
        #[arg(long, value_enum, default_value_t = Precision::Int8)]
        precision: Precision,
        /// Demonstrations at the artifact's image size (e.g. the training HDF5).
        #[arg(long, value_name = "DATA.hdf5")]
        calibration: PathBuf,
        /// Calibration frame budget (H frames per window); a smaller file calibrates on
        /// every window the check windows leave.
        #[arg(long, default_value_t = 4096)]
        frames: u32,
        #[arg(long, value_enum, default_value_t = CalibrationMethod::Minmax)]
        method: CalibrationMethod,
        /// The share of values kept (central, %) for --method percentile.
        #[arg(long, default_value_t = 99.99)]
        percentile: f64,
        /// Backends to make (and verify) graphs for; ort needs a build with it.
        #[arg(long, value_enum, value_delimiter = ',', default_values_t = default_backends())]
        backends: Vec<BackendKind>,
        /// Windows held out of the calibration to verify on.
        #[arg(long, default_value_t = quantize::CHECK_WINDOWS)]
        check_windows: u32,
        /// Seed of the calibration and check windows' draw.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Largest |diff| of the action mean and std against float32 (controller units, any
        /// action dimension) allowed on the --gate-quantile share of the check windows
        /// (default 0.05 for int8, 0.01 for bf16).
        #[arg(long)]
        tolerance: Option<f32>,
        /// Which quantile of the check windows' errors (nearest rank) must be within
        /// --tolerance: 0.95 lets the 5% largest through (a max over windows grows with their
        /// number); 1 gates on the largest. The max and mean are measured either way.
        #[arg(long, default_value_t = quantize::GATE_QUANTILE)]
        gate_quantile: f32,
        /// Weight bits of the onnxruntime graphs. 7: onnxruntime on an x86 CPU without VNNI
        /// adds pairs of u8 x s8 products in saturating int16 (VPMADDUBSW), which 8-bit weights
        /// overflow; 8: for targets with VNNI or an ARM dot product. tract's are always 8
        /// (its integer kernels accumulate in int32).
        #[arg(long, default_value_t = 7, value_parser = clap::value_parser!(u8).range(7..=8))]
        ort_weight_bits: u8,
        /// Activations of the onnxruntime graphs: s8 (S8S8) or u8 (U8S8, what onnxruntime's
        /// x86 integer kernels multiply: its int8 encoder ran 0.82x float32 against S8S8's 1.31x
        /// on a VNNI CPU, results/precision-zen5.md). tract's are int8.
        #[arg(long, value_enum, default_value_t = monolift_artifact::Activations::S8)]
        ort_activations: monolift_artifact::Activations,
    },
    /// Meta-World scripted-expert demonstrations with simulator depth (runs
    /// `python -m monolift_train collect` in the project's environment).
    Collect {
        #[arg(long)]
        config: PathBuf,
        /// Comma-separated tasks (default: the config's data.tasks).
        #[arg(long)]
        tasks: Option<String>,
        /// Successful demonstrations per task (default: data.demos_per_task).
        #[arg(long)]
        demos: Option<u32>,
        #[arg(long)]
        seed: Option<u64>,
        /// Output HDF5 (default: the config's data.path).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The whole pipeline for a config: Python setup, data (collected; with
    /// `data.origin = "file"`, an imported file checked), train, export, then package and
    /// verify; stages whose outputs are up to date are skipped. Leaves OUT/joint.onnx,
    /// OUT/golden.npz and the artifact in OUT/artifact/.
    Build {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Override one config field for every stage (repeatable), e.g.
        /// `--set loss.variant=rgb-only --set train.seed=1`.
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        sets: Vec<String>,
    },
}

fn load(path: &Path, max: u64) -> Result<onnx_protobuf::ModelProto, Error> {
    let m = proto::read_model(path, max)?;
    validate::validate(&m, path.parent())?;
    Ok(m)
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.cmd {
        Cmd::Inspect { model, json } => {
            let m = load(&model, cli.max_bytes)?;
            let r = inspect::inspect(&m)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", inspect::render_text(&r));
            }
        }
        Cmd::Strip {
            model,
            outputs,
            out,
            json,
        } => {
            let mut m = load(&model, cli.max_bytes)?;
            let rep = passes::strip::strip(&mut m, &outputs)?;
            proto::write_model(&m, &out, Some(&model))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                println!(
                    "{} -> {}: kept {} nodes; removed {} nodes {:?}, {} initializers, {} parameters, inputs {:?}, outputs {:?}, {} value_info, opsets {:?}, functions {:?}",
                    model.display(), out.display(), rep.kept_nodes, rep.removed_nodes, rep.removed_ops, rep.removed_initializers,
                    rep.removed_parameters, rep.removed_inputs, rep.removed_outputs, rep.removed_value_info, rep.removed_opsets, rep.removed_functions
                );
            }
        }
        Cmd::Split {
            model,
            boundary,
            outputs,
            frame_axis,
            out,
        } => {
            let m = load(&model, cli.max_bytes)?;
            let boundary = match boundary {
                Some(b) => b,
                None => package::ExportMeta::read(&m)?
                    .boundary
                    .context("no --boundary given and the model has no encoder-boundary metadata")?,
            };
            let outputs = if outputs.is_empty() {
                vec![
                    monolift_converter::contract::STUDENT_ACTION_MEAN.into(),
                    monolift_converter::contract::STUDENT_ACTION_STD.into(),
                ]
            } else {
                outputs
            };
            let (enc, tmp, rep) = passes::split::split(&m, &boundary, &outputs, frame_axis)?;
            std::fs::create_dir_all(&out).map_err(|source| Error::Write {
                path: out.clone(),
                source,
            })?;
            proto::write_model(&enc, &out.join(package::ENCODER_FILE), Some(&model))?;
            proto::write_model(&tmp, &out.join(package::TEMPORAL_FILE), Some(&model))?;
            println!("{}", serde_json::to_string_pretty(&rep)?);
        }
        Cmd::Keygen { out } => {
            let pk = monolift_artifact::signature::keygen(&out).map_err(Error::Invalid)?;
            println!(
                "{}",
                serde_json::json!({"secret_key": out, "public_key_file": format!("{}.pub", out.display()), "public_key": pk})
            );
        }
        Cmd::Package {
            joint,
            out,
            golden,
            no_verify,
            target,
            depth_model,
            sign,
        } => {
            let root = pipeline::find_root().unwrap_or_else(|| PathBuf::from("."));
            let target = match (target, depth_model) {
                (Target::Rgbd, Some(d)) => package::Deploy::Rgbd { depth_model: d },
                (Target::Rgbd, None) => {
                    anyhow::bail!(Error::Invalid("--target rgbd needs --depth-model DEPTH.onnx".into()))
                }
                (_, Some(_)) => anyhow::bail!(Error::Invalid("--depth-model is only for --target rgbd".into())),
                (Target::RgbdSensor, None) => package::Deploy::RgbdSensor,
                (Target::Student, None) => package::Deploy::Student,
            };
            let opts = package::PackageOptions {
                git_commit: pipeline::git_commit(&root),
                max_bytes: cli.max_bytes,
                target,
            };
            if let Some(key) = &sign {
                // read the key before packaging: a bad key file fails before anything is written
                monolift_artifact::signature::sign(b"", key).map_err(Error::Invalid)?;
            }
            let rep = package::package(&joint, &out, &opts)?;
            println!("{}", serde_json::to_string_pretty(&rep)?);
            if let Some(key) = &sign {
                let mpath = out.join(monolift_artifact::manifest::MANIFEST_FILE);
                let bytes = std::fs::read(&mpath).map_err(|source| Error::Read {
                    path: mpath.clone(),
                    source,
                })?;
                let sig = monolift_artifact::signature::sign(&bytes, key).map_err(Error::Invalid)?;
                let text = serde_json::to_vec_pretty(&sig)?;
                proto::write_atomic(&out.join(monolift_artifact::signature::SIGNATURE_FILE), &text)?;
                eprintln!("[package] signed with ed25519 key {}", sig.public_key);
            }
            if !no_verify {
                let golden = golden.unwrap_or_else(|| joint.with_file_name("golden.npz"));
                report_verify(verify::verify(&out, &golden, 1e-4)?, false)?;
            }
        }
        Cmd::Verify {
            artifact,
            golden,
            tolerance,
            windows,
            json,
        } => {
            let golden = golden.unwrap_or_else(|| artifact.join("..").join("golden.npz"));
            let mut rep = verify::verify(&artifact, &golden, tolerance)?;
            let art = monolift_artifact::Artifact::load(&artifact)?;
            if let Some(q) = &art.manifest.quantization {
                let windows = windows.unwrap_or_else(|| quantize::check_windows_path(&artifact));
                let mut kinds = Vec::new();
                for (name, _) in q.backends() {
                    match default_backends().into_iter().find(|k| k.as_str() == name) {
                        Some(k) => kinds.push(k),
                        None => eprintln!(
                            "note: the {} {name} graphs are not checked: this build has no {name} backend",
                            art.manifest.precision
                        ),
                    }
                }
                for c in verify::verify_quantized(&art, &windows, &kinds)? {
                    rep.checks.push(verify::Check {
                        what: format!(
                            "{} {} {} vs fp32 (action units)",
                            art.manifest.precision, c.backend, c.output
                        ),
                        max_abs_diff: c.max_abs_diff,
                        quantile: q
                            .gate_quantile
                            .zip(c.quantile_abs_diff)
                            .map(|(quantile, abs_diff)| verify::QuantileGate { quantile, abs_diff }),
                        tolerance: c.tolerance,
                        ok: verify::within(&c),
                    });
                }
                rep.ok = rep.checks.iter().all(|c| c.ok);
            }
            report_verify(rep, json)?;
        }
        Cmd::Quantize {
            artifact,
            out,
            precision,
            calibration,
            frames,
            method,
            percentile,
            backends,
            check_windows,
            seed,
            tolerance,
            gate_quantile,
            ort_weight_bits,
            ort_activations,
        } => {
            let root = pipeline::find_root().context("cannot find the repository root (set MONOLIFT_ROOT)")?;
            let opts = quantize::QuantizeOptions {
                python: pipeline::default_python(&root),
                root,
                precision,
                calibration,
                frames,
                method,
                percentile,
                backends,
                seed,
                check_windows,
                tolerance: tolerance.unwrap_or(match precision {
                    monolift_artifact::Precision::Bf16 => quantize::BF16_TOLERANCE,
                    _ => quantize::INT8_TOLERANCE,
                }),
                gate_quantile,
                ort_weight_bits,
                ort_activations,
                max_bytes: cli.max_bytes,
            };
            let rep = quantize::quantize(&artifact, &out, &opts)?;
            println!("{}", serde_json::to_string_pretty(&rep)?);
        }
        Cmd::Collect {
            config,
            tasks,
            demos,
            seed,
            out,
        } => {
            let root = pipeline::find_root().context("cannot find the repository root (set MONOLIFT_ROOT)")?;
            let mut args: Vec<String> = vec![
                "collect".into(),
                "--config".into(),
                std::path::absolute(&config)?.display().to_string(),
            ];
            if let Some(t) = tasks {
                args.extend(["--tasks".into(), t]);
            }
            if let Some(d) = demos {
                args.extend(["--demos".into(), d.to_string()]);
            }
            if let Some(s) = seed {
                args.extend(["--seed".into(), s.to_string()]);
            }
            if let Some(o) = out {
                args.extend(["--out".into(), std::path::absolute(&o)?.display().to_string()]);
            }
            pipeline::python_stage(&pipeline::default_python(&root), &root, "collect", &args)?;
        }
        Cmd::Build { config, out, sets } => {
            let root = pipeline::find_root().context("cannot find the repository root (set MONOLIFT_ROOT)")?;
            let opts = pipeline::BuildOptions {
                python: pipeline::default_python(&root),
                git_commit: pipeline::git_commit(&root),
                config: std::path::absolute(&config)?,
                out: std::path::absolute(&out)?,
                root,
                max_bytes: cli.max_bytes,
                sets,
            };
            pipeline::build(&opts)?;
        }
    }
    Ok(())
}

/// The backends this build has: tract, and ort when built with it.
fn default_backends() -> Vec<BackendKind> {
    [BackendKind::Tract, BackendKind::Ort]
        .into_iter()
        .filter(|&k| backend::built(k))
        .collect()
}

fn report_verify(rep: verify::VerifyReport, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        for c in &rep.checks {
            let ok = if c.ok { "ok" } else { "FAILED" };
            match &c.quantile {
                Some(g) => println!(
                    "{:<44} {} |diff| {:.3e} (max {:.3e})  tolerance {:.0e}  {ok}",
                    c.what,
                    quantize::quantile_label(g.quantile),
                    g.abs_diff,
                    c.max_abs_diff,
                    c.tolerance,
                ),
                None => println!(
                    "{:<44} max |diff| {:.3e}  tolerance {:.0e}  {ok}",
                    c.what, c.max_abs_diff, c.tolerance,
                ),
            }
        }
    }
    if !rep.ok {
        return Err(Error::Verify(format!(
            "{} of {} checks over tolerance",
            rep.checks.iter().filter(|c| !c.ok).count(),
            rep.checks.len()
        ))
        .into());
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::from(exit::OK as u8),
        Err(e) => {
            eprintln!("error: {e:#}");
            let code = e
                .downcast_ref::<Error>()
                .map(Error::exit_code)
                .unwrap_or(exit::INTERNAL);
            ExitCode::from(code as u8)
        }
    }
}
