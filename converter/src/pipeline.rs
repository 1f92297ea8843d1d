//! `build`: the whole pipeline for one config, each stage skipped when its outputs are
//! up to date.
//!
//! ```text
//! setup   scripts/setup.sh                          -> .venv (pinned requirements)
//! data    python -m monolift_train data             -> the config's data.path (+ heatmaps;
//!                                                      data.origin = "file": checked, not collected)
//! train   python -m monolift_train train --resume   -> OUT/run/last.pt
//! export  python -m monolift_train export           -> OUT/joint.onnx, OUT/golden.npz
//! package strip + split                             -> OUT/artifact/
//!         (the rgbd variant: --target rgbd-sensor)
//! verify  golden.npz through the artifact (tract)
//! ```
//! Up to date means: the stage's stamp in `OUT/.stamps/` records the same key, made from
//! the config file's bytes and the previous stage's key, and its outputs exist.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use monolift_artifact::hash::sha256_bytes;

use crate::error::{Error, Result};

pub struct BuildOptions {
    pub config: PathBuf,
    pub out: PathBuf,
    /// Repository root (holds scripts/ and train_py/).
    pub root: PathBuf,
    pub python: PathBuf,
    pub git_commit: String,
    pub max_bytes: u64,
    /// `SECTION.KEY=VALUE` config overrides, passed to every Python stage (`--set`).
    pub sets: Vec<String>,
}

/// The repository root: `MONOLIFT_ROOT`, else the first ancestor of the current
/// directory (or of this executable) that holds `train_py/monolift_train`.
pub fn find_root() -> Option<PathBuf> {
    if let Ok(r) = std::env::var("MONOLIFT_ROOT") {
        return Some(PathBuf::from(r));
    }
    let holds = |p: &Path| p.join("train_py/monolift_train/__init__.py").is_file();
    let from_cwd = std::env::current_dir()
        .ok()
        .and_then(|d| d.ancestors().find(|p| holds(p)).map(Path::to_path_buf));
    from_cwd.or_else(|| {
        std::env::current_exe()
            .ok()
            .and_then(|e| e.ancestors().find(|p| holds(p)).map(Path::to_path_buf))
    })
}

pub fn default_python(root: &Path) -> PathBuf {
    std::env::var_os("MONOLIFT_PYTHON_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"))
}

pub fn git_commit(root: &Path) -> String {
    Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(root)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

fn run(stage: &str, cmd: &mut Command) -> Result<()> {
    eprintln!("[{stage}] {:?}", cmd);
    let status = cmd.status().map_err(|e| Error::Stage {
        stage: stage.into(),
        detail: format!("cannot start: {e}"),
    })?;
    if !status.success() {
        return Err(Error::Stage {
            stage: stage.into(),
            detail: format!("exited with {status}"),
        });
    }
    Ok(())
}

/// Run `python -m monolift_train ARGS` with `python`, from the repo root.
pub fn python_stage<S: AsRef<std::ffi::OsStr>>(python: &Path, root: &Path, stage: &str, args: &[S]) -> Result<()> {
    run(stage, &mut python_command(python, root, args))
}

fn python_command<S: AsRef<std::ffi::OsStr>>(python: &Path, root: &Path, args: &[S]) -> Command {
    let mut c = Command::new(python);
    c.arg("-m")
        .arg("monolift_train")
        .args(args)
        .current_dir(root)
        .env("PYTHONUNBUFFERED", "1");
    c
}

/// [`python_stage`] for a stage whose exit code 2 means bad input (the Python side's
/// `EXIT_BAD_INPUT`; its message is on stderr): that is an [`Error::Invalid`] here too.
pub fn python_stage_input<S: AsRef<std::ffi::OsStr>>(
    python: &Path,
    root: &Path,
    stage: &str,
    args: &[S],
) -> Result<()> {
    let mut c = python_command(python, root, args);
    eprintln!("[{stage}] {:?}", c);
    let status = c.status().map_err(|e| Error::Stage {
        stage: stage.into(),
        detail: format!("cannot start: {e}"),
    })?;
    match status.code() {
        Some(0) => Ok(()),
        Some(2) => Err(Error::Invalid(format!(
            "stage '{stage}' refused its input (the reason is above)"
        ))),
        _ => Err(Error::Stage {
            stage: stage.into(),
            detail: format!("exited with {status}"),
        }),
    }
}

struct Stamps {
    dir: PathBuf,
}

impl Stamps {
    fn fresh(&self, stage: &str, key: &str, outputs: &[&Path]) -> bool {
        std::fs::read_to_string(self.dir.join(stage))
            .map(|s| s.trim() == key)
            .unwrap_or(false)
            && outputs.iter().all(|p| p.exists())
    }
    fn mark(&self, stage: &str, key: &str) -> Result<()> {
        std::fs::create_dir_all(&self.dir).map_err(|source| Error::Write {
            path: self.dir.clone(),
            source,
        })?;
        crate::proto::write_atomic(&self.dir.join(stage), key.as_bytes())
    }
}

pub fn build(o: &BuildOptions) -> Result<()> {
    let t0 = Instant::now();
    let cfg_bytes = std::fs::read(&o.config).map_err(|source| Error::Read {
        path: o.config.clone(),
        source,
    })?;
    std::fs::create_dir_all(&o.out).map_err(|source| Error::Write {
        path: o.out.clone(),
        source,
    })?;
    let stamps = Stamps {
        dir: o.out.join(".stamps"),
    };
    let sets: Vec<String> = o.sets.iter().flat_map(|s| ["--set".to_string(), s.clone()]).collect();
    let py = |stage: &str, args: &[&str]| {
        let mut all: Vec<&str> = args.to_vec();
        all.extend(sets.iter().map(String::as_str));
        python_stage(&o.python, &o.root, stage, &all)
    };
    let cfg = o.config.to_string_lossy().into_owned();
    let run_dir = o.out.join("run");
    let ckpt = run_dir.join("last.pt");
    let artifact = o.out.join("artifact");
    let joint = o.out.join("joint.onnx");
    let golden = o.out.join("golden.npz");
    let step = |name: &str, n: usize| eprintln!("== [{n}/6] {name} ({:.0} s so far)", t0.elapsed().as_secs_f64());

    step("setup", 1);
    run("setup", Command::new("bash").arg(o.root.join("scripts/setup.sh")))?;

    // The overrides are part of what the stages compute from.
    let mut key = if o.sets.is_empty() {
        sha256_bytes(&cfg_bytes)
    } else {
        sha256_bytes(format!("{}/{}", sha256_bytes(&cfg_bytes), o.sets.join("\n")).as_bytes())
    };
    let mut chain = |stage: &str| {
        key = sha256_bytes(format!("{key}/{stage}").as_bytes());
        key.clone()
    };

    step("data", 2);
    let k = chain("data");
    if stamps.fresh("data", &k, &[]) {
        eprintln!("[data] up to date");
    } else {
        py("data", &["data", "--config", &cfg])?;
        stamps.mark("data", &k)?;
    }

    step("train", 3);
    let k = chain("train");
    if stamps.fresh("train", &k, &[&ckpt]) {
        eprintln!("[train] up to date: {}", ckpt.display());
    } else {
        let rd = run_dir.to_string_lossy().into_owned();
        // --resume: an interrupted build continues its run instead of starting over; a run
        // of an edited config is moved aside (OUT/run.<sha12>) and training starts over.
        py(
            "train",
            &[
                "train",
                "--config",
                &cfg,
                "--out-dir",
                &rd,
                "--resume",
                "--restart-if-changed",
            ],
        )?;
        stamps.mark("train", &k)?;
    }

    step("export", 4);
    let k = chain("export");
    if stamps.fresh("export", &k, &[&joint, &golden]) {
        eprintln!("[export] up to date: {}", joint.display());
    } else {
        let (c, od) = (
            ckpt.to_string_lossy().into_owned(),
            o.out.to_string_lossy().into_owned(),
        );
        py(
            "export",
            &["export", "--config", &cfg, "--checkpoint", &c, "--out", &od],
        )?;
        stamps.mark("export", &k)?;
    }

    step("package", 5);
    // The compiler itself is an input of this stage: a rebuilt monolift-compile repackages.
    let me = std::env::current_exe()
        .ok()
        .and_then(|p| monolift_artifact::hash::sha256_file(&p).ok())
        .unwrap_or_default();
    let k = chain(&format!("package/{me}"));
    if stamps.fresh("package", &k, &[&artifact.join("manifest.json")]) {
        eprintln!("[package] up to date: {}", artifact.display());
    } else {
        let target = crate::package::build_target(&crate::proto::read_model(&joint, o.max_bytes)?)?;
        let rep = crate::package::package(
            &joint,
            &artifact,
            &crate::package::PackageOptions {
                git_commit: o.git_commit.clone(),
                max_bytes: o.max_bytes,
                target: target.clone(),
            },
        )?;
        if target == crate::package::Deploy::Student {
            eprintln!(
                "[package] {} — student {} parameters, removed {} teacher nodes ({} parameters), inputs removed: {:?}",
                artifact.display(),
                rep.parameters["student"],
                rep.strip.removed_nodes,
                rep.strip.removed_parameters,
                rep.strip.removed_inputs
            );
        } else {
            eprintln!(
                "[package] {} — {} baseline: rgbd.onnx {} parameters (depth from the sensor, heatmap in the graph)",
                artifact.display(),
                target.target(),
                rep.parameters["rgbd"]
            );
        }
        stamps.mark("package", &k)?;
    }

    step("verify", 6);
    let rep = crate::verify::verify(&artifact, &golden, 1e-4)?;
    for c in &rep.checks {
        eprintln!(
            "[verify] {:<44} max |diff| {:.2e} (tolerance {:.0e}) {}",
            c.what,
            c.max_abs_diff,
            c.tolerance,
            if c.ok { "ok" } else { "FAILED" }
        );
    }
    if !rep.ok {
        return Err(Error::Verify(
            "the artifact does not reproduce the golden outputs".into(),
        ));
    }
    eprintln!(
        "== build done in {:.0} s: {}",
        t0.elapsed().as_secs_f64(),
        artifact.display()
    );
    Ok(())
}
