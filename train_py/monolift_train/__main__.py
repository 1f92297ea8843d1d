"""``python -m monolift_train``: the training-side stages (monolift-compile calls these).

Exit codes: 0 success, 1 unexpected error, 2 bad input (config, dataset, checkpoint,
export path): the message names the file and the problem.
"""

from __future__ import annotations

import argparse
import json
import sys

from . import config as config_mod
from . import names

EXIT_BAD_INPUT = 2


def _cfg(args) -> config_mod.Config:
    cfg = config_mod.load(args.config)
    return config_mod.override(cfg, getattr(args, "set", None) or [])


def cmd_synth(args) -> None:
    from .paths import resolve
    from .synth import make_dataset

    cfg = _cfg(args)
    out = resolve(args.out or cfg.data.path)
    make_dataset(
        out,
        cfg.model.image_size,
        cfg.data.synthetic_episodes,
        cfg.data.synthetic_steps,
        args.seed if args.seed is not None else cfg.data_seed,
        cfg.data.camera,
    )
    print(f"synthetic dataset: {out}")


def cmd_collect(args) -> None:
    from .collect import collect_config
    from .paths import resolve

    cfg = _cfg(args)
    tasks = [t for t in args.tasks.split(",") if t] if args.tasks else None
    try:
        collect_config(cfg, resolve(args.out or cfg.data.path), tasks, args.demos, args.seed)
    except ValueError as e:  # unknown task, bad camera: user input
        raise config_mod.ConfigError(str(e)) from None


def cmd_import_lerobot(args) -> None:
    from pathlib import Path

    from .lerobot import config_snippet, import_lerobot

    def progress(i, n):
        print(f"\rimport-lerobot: episode {i}/{n}", end="" if i < n else "\n", file=sys.stderr, flush=True)

    r = import_lerobot(
        args.dataset,
        args.out,
        args.camera,
        episodes=args.episodes,
        size=args.size,
        action_key=args.action_key,
        state_key=args.state_key,
        depth_key=args.depth_key,
        stats_from_file=args.stats_from_file,
        progress=progress,
    )
    print(
        f"import-lerobot: {r.name} ({r.version}, {r.fps:g} fps): {r.episodes} episodes, {r.frames} frames of "
        f"{r.camera_key} at {r.image_size[0]}x{r.image_size[1]}"
        + (f" with depth from {r.depth_key}" if r.depth_key else "")
        + f"; actions {r.action_key} ({r.action_dim}-D, statistics {r.stats})"
        + (f", state {r.state_key}" if r.state_key else "")
        + f"; {len(r.instructions)} instructions -> {Path(r.out)}"
    )
    snippet = config_snippet(r)
    if args.config_out:
        Path(args.config_out).write_text(
            f'# written by import-lerobot from {args.dataset}\nname = "{Path(args.out).stem}"\n\n' + snippet + "\n"
        )
        print(f"import-lerobot: config written to {args.config_out}")
    else:
        print("config for this file:\n" + snippet)


def cmd_import_libero(args) -> None:
    from pathlib import Path

    from .libero import import_libero

    n = import_libero([Path(f) for f in args.files], Path(args.out), args.camera, args.size)
    print(f"import-libero: {n} demos from {len(args.files)} files -> {args.out}")


def cmd_eval(args) -> None:
    from .evaluate import evaluate

    cfg = _cfg(args)
    tasks = [t for t in args.tasks.split(",") if t] if args.tasks else None
    episodes = args.episodes or cfg.data.demos_per_task
    r = evaluate(
        args.artifact,
        cfg,
        args.out or f"{args.artifact}/../eval",
        episodes,
        tasks,
        args.runtime,
        args.workers,
        args.backend,
    )
    a = r["average"]
    print(
        f"eval: average success {a['rate']:.1%} (95% CI {a['ci95'][0]:.0%}-{a['ci95'][1]:.0%}) over "
        f"{a['episodes']} episodes"
    )


def cmd_study(args) -> None:
    from pathlib import Path

    from .study import run_pilot, run_study

    if args.study == "pilot":
        cfg = _cfg(args)
        out = Path(args.out or f"results/{cfg.name}-pilot")
        r = run_pilot(args.config, out, args.set, args.compiler, args.runtime, args.workers)
        print((out / "pilot.md").read_text())
        print(f"pilot: {r['seconds']} s; chosen {r['chosen']} at {r['steps']} steps")
        return
    seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    variants = [v for v in args.variants.split(",") if v] if args.variants else None
    cfg = _cfg(args)
    r = run_study(
        args.study,
        args.config,
        args.out or f"results/{cfg.name}-{args.study}",
        seeds,
        args.episodes or cfg.data.demos_per_task,
        variants,
        args.set,
        args.compiler,
        args.runtime,
        args.workers,
        depth_weights=args.depth_weights,
        allow_mixed=args.allow_mixed,
    )
    print((Path(args.out or f"results/{cfg.name}-{args.study}") / "study.md").read_text())
    print(f"study: {r['seconds']} s")


def cmd_frames(args) -> None:
    """Write one demo's RGB frames as PNG files (recorded frames for monolift-run)."""
    from pathlib import Path

    from PIL import Image

    from .dataset import read_dataset
    from .paths import resolve

    cfg = _cfg(args)
    d = read_dataset(resolve(cfg.data.path), cfg.data.camera)
    if not 0 <= args.demo < len(d.demo_names):
        raise config_mod.ConfigError(f"{d.path}: no demo {args.demo} (has {len(d.demo_names)})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    a, b = d.offsets[args.demo], d.offsets[args.demo + 1]
    for i, frame in enumerate(d.rgb[a:b]):
        Image.fromarray(frame).save(out / f"{i:05d}.png")
    print(
        json.dumps(
            {
                "frames": int(b - a),
                "out": str(out),
                "instruction": d.instructions[args.demo],
                "task": d.tasks[args.demo],
            }
        )
    )


def cmd_export_depth(args) -> None:
    from . import depth_estimator as de

    if args.weights:
        model, what, tag = de.load(f"{de.PREFIX}{args.weights}"), f"weights from {args.weights}", args.weights
    else:
        model, what = de.random_model(args.variant), "random weights (latency does not depend on them)"
        tag = "random (seed 0)"
    n = sum(p.numel() for p in model.parameters())
    de.export_onnx(model, args.out, args.input_size, variant="" if args.weights else args.variant, weights=tag)
    print(
        json.dumps(
            {
                "out": args.out,
                "variant": None if args.weights else args.variant,
                "weights": what,
                "parameters": n,
                "input_size": args.input_size,
            }
        )
    )


def cmd_data(args) -> None:
    """The data stage of a config: the synthetic generator or the simulator collector,
    then heatmaps when the variant has a teacher."""
    from .heatmaps import write_heatmaps
    from .paths import resolve

    cfg = _cfg(args)
    files = [(resolve(cfg.data.path), cfg.data_seed, None)]
    if cfg.data.heldout_path:  # validation during training: other task variations, other attempts
        files.append((resolve(cfg.data.heldout_path), cfg.data.heldout_seed, cfg.data.heldout_demos))
    for out, seed, demos in files:
        if cfg.data.synthetic:
            from .synth import make_dataset

            make_dataset(
                out,
                cfg.model.image_size,
                demos or cfg.data.synthetic_episodes,
                cfg.data.synthetic_steps,
                seed,
                cfg.data.camera,
            )
            print(f"data: synthetic dataset {out}")
        elif cfg.data.origin == "file":
            from .dataset import DatasetError, read_dataset

            if not out.exists():
                raise DatasetError(
                    f"{out}: data.origin is 'file' but there is no such file; make it with "
                    f"`python -m monolift_train import-lerobot DATASET --camera KEY --out {out}` "
                    f"(or import-libero)"
                )
            d = read_dataset(out, cfg.data.camera, cfg.data.tasks or None)
            print(
                f"data: {out}: {len(d.demo_names)} demos, {len(d.actions)} frames (data.origin = 'file': not collected)"
            )
        else:
            from .collect import collect_config

            collect_config(cfg, out, demos=demos, seed=seed)
        if cfg.loss.needs_heatmaps:
            n = write_heatmaps(out, cfg.data.camera, cfg.data.depth_source, cfg.data.heatmap_range)
            print(f"data: heatmaps written for {n} demos of {out}")


def cmd_heatmaps(args) -> None:
    from .heatmaps import write_heatmaps
    from .paths import resolve

    cfg = _cfg(args)
    path = resolve(args.data or cfg.data.path)
    if args.report:
        from .heatmaps import range_report

        r = range_report(path, cfg.data.camera, cfg.data.heatmap_range)
        ranged = f"on [{r['range'][0]:g}, {r['range'][1]:g}] m" if "range" in r else None
        print(f"heatmaps: {path}, {r['frames']} frames of {cfg.data.camera}; levels that 1 cm of relief spans:")
        print(f"  {'depth':>14}  {'per-frame min-max':>17}" + (f"  {ranged:>20}" if ranged else ""))
        for row in r["rows"]:
            line = f"  p{row['percentile']:<2} {row['depth_m']:8.3f} m  {row['per_frame']:17.2f}"
            print(line + (f"  {row['range']:20.2f}" if ranged else ""))
        if ranged:
            print(
                f"  {ranged} clips {100 * r['clipped_near']:.1f}% of pixels near and {100 * r['clipped_far']:.1f}% far"
            )
        else:
            print("  (--set data.heatmap_range=[NEAR, FAR] adds a fixed range's column)")
        return
    n = write_heatmaps(path, cfg.data.camera, cfg.data.depth_source, cfg.data.heatmap_range)
    how = f"range {cfg.data.heatmap_range} m" if cfg.data.heatmap_range else "per-frame min-max"
    print(f"heatmaps: {n} demos written to {path} (source {cfg.data.depth_source}, {how})")


def cmd_train(args) -> None:
    from .train import train

    cfg = _cfg(args)
    overrides = {}
    if args.steps is not None:
        overrides["steps"] = args.steps
    if args.out_dir is not None:
        overrides["out_dir"] = args.out_dir
    if args.device is not None:
        overrides["device"] = args.device
    if overrides:
        cfg = cfg.replace(train=overrides)
    last = train(
        cfg,
        resume=args.resume,
        fresh=args.fresh,
        stop_after=args.stop_after,
        restart_if_changed=args.restart_if_changed,
    )
    print(f"checkpoint: {last}")


def cmd_export(args) -> None:
    from .export import export

    report = export(_cfg(args), args.out, args.checkpoint)
    print(json.dumps(report, indent=2))


def cmd_validate(args) -> None:
    from .validate import validate

    r = validate(args.checkpoint, args.data, args.batch_size)
    if args.json:
        print(json.dumps(r, indent=2))
        return
    paths = [p for p in ("student", "teacher", "teacher_shuffled") if p in r]
    print(
        f"validate: {r['checkpoint']} (step {r['step']}) on {r['windows']} held-out windows of {r['data']}: "
        + "; ".join(f"{p} NLL {r[p]['nll']:.4f} MSE {r[p]['mse']:.4f}" for p in paths)
        + (
            f"; the teacher's action moves {r['heatmap_shift']:.4f} (RMS, normalised) with shuffled heatmaps"
            if "heatmap_shift" in r
            else ""
        )
    )


def cmd_probe(args) -> None:
    from .probe import probe

    r = probe(args.checkpoint, args.data, args.frames)
    if args.json:
        print(json.dumps(r, indent=2))
        return
    print(
        f"probe: {r['checkpoint']} ({r['variant']}, step {r['step']}) on {r['data']}: "
        f"{r['frames_fit']} frames fit, {r['frames_test']} test; held-out R^2"
    )
    print(f"  {'tokens':<10}" + "".join(f"{t:>9}" for t in r["targets"]))
    for kind, x in r["r2"].items():
        print(f"  {kind:<10}" + "".join(f"{x[t]:>9.3f}" for t in r["targets"]))


def cmd_quantize(args) -> None:
    from .quantize import quantize

    r = quantize(
        args.artifact,
        args.calibration,
        args.out_dir,
        frames=args.frames,
        method=args.method,
        percentile=args.percentile,
        backends=tuple(args.backends.split(",")),
        seed=args.seed,
        threads=args.threads,
        check_windows=args.check_windows,
        ort_weight_bits=args.ort_weight_bits,
        precision=args.precision,
        ort_activations=args.ort_activations,
    )
    print(json.dumps(r, indent=2))


def cmd_params(args) -> None:
    from .model import MonoLift, format_breakdown, parameter_breakdown

    parts = parameter_breakdown(MonoLift(_cfg(args)))
    print(json.dumps(parts, indent=2) if args.json else format_breakdown(parts))


def cmd_names(args) -> None:
    print(json.dumps(names.as_dict(), indent=2, sort_keys=True))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m monolift_train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="cmd", required=True)

    def with_config(sp):
        sp.add_argument("--config", required=True, help="TOML config in models/")
        sp.add_argument(
            "--set",
            action="append",
            metavar="SECTION.KEY=VALUE",
            help="override one config field (repeatable), e.g. --set loss.variant=rgb-only "
            "--set train.seed=1; VALUE is TOML, a bare word is a string",
        )
        return sp

    s = with_config(sub.add_parser("synth", help="write a synthetic dataset in the demo format"))
    s.add_argument("--out", help="HDF5 path (default: data.path of the config)")
    s.add_argument("--seed", type=int, help="generator seed (default: data.seed, else train.seed)")
    s.set_defaults(fn=cmd_synth)

    s = with_config(sub.add_parser("collect", help="Meta-World scripted-expert demonstrations with simulator depth"))
    s.add_argument("--tasks", help="comma-separated tasks (default: data.tasks)")
    s.add_argument("--demos", type=int, help="successful demos per task (default: data.demos_per_task)")
    s.add_argument("--seed", type=int, help="collection seed (default: data.seed, else train.seed)")
    s.add_argument("--out", help="HDF5 path (default: data.path)")
    s.set_defaults(fn=cmd_collect)

    s = sub.add_parser(
        "import-lerobot",
        help="convert a LeRobot dataset on disk (codebase v3.0 or v2.1) into a "
        "MonoLift dataset: one camera, the actions, the instructions, depth if it has a depth video",
    )
    s.add_argument("dataset", help="the dataset directory (holds meta/info.json)")
    s.add_argument("--camera", required=True, help="camera feature key, e.g. observation.images.front")
    s.add_argument("--out", required=True, help="output HDF5 (written to a temporary file, then renamed)")
    s.add_argument("--episodes", help="episode indices, e.g. 0,2,5-9 (default: all)")
    s.add_argument(
        "--size",
        type=int,
        help="resize frames to SIZE x SIZE (bilinear; depth: nearest); needed when the frames are not square",
    )
    s.add_argument("--action-key", help="action feature (default: 'action', or the one action feature)")
    s.add_argument(
        "--state-key",
        help="state feature stored as obs/proprio (default: 'observation.state' if present; 'none' for none)",
    )
    s.add_argument(
        "--depth-key",
        help="depth video for the heatmaps (default: the one named after the camera, "
        "e.g. observation.images.front_depth; 'none' for none)",
    )
    s.add_argument(
        "--stats-from-file",
        action="store_true",
        help="take the action mean/std/min/max from "
        "meta/stats.json instead of recomputing them from the imported episodes",
    )
    s.add_argument("--config-out", help="write a config that trains on the imported file (else it is printed)")
    s.set_defaults(fn=cmd_import_lerobot)

    s = sub.add_parser(
        "import-libero",
        help="convert LIBERO task files (e.g. the 8 LIVING_ROOM_SCENE5/6 tasks) into one MonoLift dataset",
    )
    s.add_argument("files", nargs="+", help="LIBERO *_demo.hdf5 files")
    s.add_argument("--out", required=True)
    s.add_argument("--camera", default="agentview")
    s.add_argument("--size", type=int, help="resize frames to SIZE x SIZE (bilinear)")
    s.set_defaults(fn=cmd_import_libero)

    s = with_config(
        sub.add_parser("eval", help="closed-loop Meta-World evaluation of a compiled artifact through monolift-run")
    )
    s.add_argument("--artifact", required=True)
    s.add_argument("--episodes", type=int, help="episodes per task (default: data.demos_per_task)")
    s.add_argument("--tasks", help="comma-separated (default: data.tasks)")
    s.add_argument("--out", help="results directory (default: ARTIFACT/../eval)")
    s.add_argument("--runtime", help="monolift-run binary (default: target/release/monolift-run)")
    s.add_argument("--workers", type=int)
    s.add_argument("--backend", default="tract", choices=["tract", "ort"])
    s.set_defaults(fn=cmd_eval)

    s = with_config(
        sub.add_parser(
            "study",
            help="train, compile and evaluate a study's variants over "
            "several seeds (ablation: TriKD, w/o spatial/temporal/action, RGB-only; "
            "transfer: an RT-1-style discretised head with and without spatial + temporal; "
            "rgbd: the RGB+Depth baseline, depth at inference, beside TriKD and RGB-only; "
            "depth-quality: TriKD on simulator depth vs Depth Anything V2 heatmaps; "
            "hard: RGB-only, RGB+Depth, TriKD and joint (no distillation) on models/hard.toml; "
            "frozen-teacher: RGB-only, RGB+Depth, and TriKD from that RGB+Depth run frozen "
            "(exploratory); "
            "pilot: choose the hard study's tasks with RGB-only alone, seed 100)",
        )
    )
    s.add_argument(
        "study", choices=["ablation", "transfer", "rgbd", "depth-quality", "hard", "frozen-teacher", "pilot"]
    )
    s.add_argument("--seeds", default="0,1,2", help="training seeds, comma-separated (default 0,1,2)")
    s.add_argument("--episodes", type=int, help="evaluation episodes per task and run (default: data.demos_per_task)")
    s.add_argument("--variants", help="a subset, comma-separated (default: all of the study's)")
    s.add_argument("--out", help="results directory (default: results/<config name>-<study>)")
    s.add_argument("--compiler", help="monolift-compile binary (default: target/release/monolift-compile)")
    s.add_argument("--runtime", help="monolift-run binary (default: target/release/monolift-run)")
    s.add_argument("--workers", type=int, help="evaluation processes")
    s.add_argument(
        "--allow-mixed",
        action="store_true",
        help="tabulate runs trained from different commits or a dirty tree (refused otherwise); the table says so",
    )
    s.add_argument(
        "--depth-weights",
        help="depth-quality: a directory with vits/, vitb/, vitl/ local Depth "
        "Anything V2 checkpoints (Hugging Face format); variants without one are skipped",
    )
    s.set_defaults(fn=cmd_study)

    s = with_config(sub.add_parser("frames", help="write one demo's frames as PNG files"))
    s.add_argument("--demo", type=int, default=0)
    s.add_argument("--out", required=True)
    s.set_defaults(fn=cmd_frames)

    s = sub.add_parser("export-depth", help="Depth Anything V2 as ONNX (for monolift-compile package --target rgbd)")
    s.add_argument("--variant", choices=["vits", "vitb", "vitl"], default="vitl")
    s.add_argument("--weights", help="local Hugging Face-format checkpoint dir (default: random weights)")
    s.add_argument("--input-size", type=int, default=518, help="square input side, a multiple of 14")
    s.add_argument("--out", required=True)
    s.set_defaults(fn=cmd_export_depth)

    s = with_config(sub.add_parser("data", help="make the config's dataset (synthetic or collected) and its heatmaps"))
    s.set_defaults(fn=cmd_data)

    s = with_config(sub.add_parser("heatmaps", help="add pseudo-coloured depth heatmaps to a dataset"))
    s.add_argument("--data", help="HDF5 path (default: data.path of the config)")
    s.add_argument(
        "--report",
        action="store_true",
        help="write nothing; print the file's depth percentiles and the heatmap levels 1 cm of relief "
        "spans at each, with per-frame min-max and on data.heatmap_range if set",
    )
    s.set_defaults(fn=cmd_heatmaps)

    s = with_config(sub.add_parser("train", help="train teacher + student (torchrun-aware)"))
    s.add_argument("--resume", action="store_true", help="continue from OUT_DIR/last.pt if present")
    s.add_argument("--fresh", action="store_true", help="start over even if OUT_DIR/last.pt exists")
    s.add_argument(
        "--restart-if-changed",
        action="store_true",
        help="with --resume: a checkpoint of another config is moved aside to OUT_DIR.<sha12> "
        "and training starts over (instead of an error)",
    )
    s.add_argument("--steps", type=int, help="override train.steps")
    s.add_argument("--out-dir", help="override train.out_dir")
    s.add_argument("--device", choices=["auto", "cpu", "cuda"], help="override train.device")
    s.add_argument(
        "--stop-after", type=int, help="stop after this many steps of this run (checkpoint written); --resume continues"
    )
    s.set_defaults(fn=cmd_train)

    s = with_config(sub.add_parser("export", help="write DIR/joint.onnx and DIR/golden.npz"))
    s.add_argument("--checkpoint", help="checkpoint to export (default: fresh weights from the seed)")
    s.add_argument("--out", required=True, help="output directory")
    s.set_defaults(fn=cmd_export)

    s = sub.add_parser(
        "validate",
        help="open-loop actor loss (NLL) and action MSE of both paths on held-out "
        "demonstrations (collect them with another --seed)",
    )
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--data", required=True, help="held-out HDF5 (with heatmaps if the variant has a teacher)")
    s.add_argument("--batch-size", type=int, default=64)
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_validate)

    s = sub.add_parser(
        "probe",
        help="ridge probe of frozen tokens (RGB, heatmap, fused; raw pixels as a floor): "
        "held-out R^2 of the end-effector height and the object's x, y, z",
    )
    s.add_argument("--checkpoint", required=True)
    s.add_argument(
        "--data",
        required=True,
        help="held-out HDF5 with obs/proprio and obs/object_pos (and heatmaps for a variant with a teacher)",
    )
    s.add_argument("--frames", type=int, default=4000, help="frames sampled from the file (default 4000)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_probe)

    s = sub.add_parser(
        "quantize",
        help="int8 graphs of a packaged student artifact, calibrated on demonstration frames "
        "(monolift-compile quantize packages and verifies them)",
    )
    s.add_argument("--artifact", required=True, help="the float32 artifact directory")
    s.add_argument("--calibration", required=True, help="demonstration HDF5 at the artifact's image size")
    s.add_argument("--out-dir", required=True, help="where the int8 graphs and quantize.json go")
    s.add_argument("--frames", type=int, default=4096, help="frame budget (default 4096; H frames per window)")
    s.add_argument("--method", default="minmax", help="minmax | percentile | entropy (default minmax)")
    s.add_argument("--percentile", type=float, default=99.99, help="for --method percentile (default 99.99)")
    s.add_argument("--backends", default="ort,tract", help="comma-separated: ort (QDQ), tract (QLinear ops)")
    s.add_argument("--seed", type=int, default=0, help="seed of the calibration windows' draw")
    s.add_argument("--threads", type=int, default=1, help="onnxruntime threads for the calibration runs")
    s.add_argument(
        "--check-windows", type=int, default=64, help="windows the calibration does not see, for verify (default 64)"
    )
    s.add_argument(
        "--ort-weight-bits",
        type=int,
        default=7,
        help="weight bits of the ort graphs: 7 (default) cannot saturate onnxruntime's int16 pair sums on "
        "x86 CPUs without VNNI; 8 for VNNI or ARM targets",
    )
    s.add_argument(
        "--ort-activations",
        default="s8",
        help="activations of the ort graphs: s8 (default, S8S8) | u8 (U8S8: onnxruntime's x86 integer kernels)",
    )
    s.add_argument(
        "--precision",
        default="int8",
        help="int8 (default) | bf16: no calibration and no graphs, only the check windows",
    )
    s.set_defaults(fn=cmd_quantize)

    s = with_config(sub.add_parser("params", help="parameter count per module"))
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_params)

    s = sub.add_parser("names", help="print the graph / metadata / dataset names as JSON")
    s.set_defaults(fn=cmd_names)
    return p


# The errors that mean bad input (exit 2), by module: a command imports only what it needs
# (torch, onnx, MuJoCo, onnxruntime take seconds), and an error can only come from a module
# that was imported.
BAD_INPUT_ERRORS = (
    ("config", "ConfigError"),
    ("dataset", "DatasetError"),
    ("checkpoint", "CheckpointError"),
    ("export", "ExportError"),
    ("render", "RenderError"),
    ("evaluate", "EvalError"),
    ("study", "StudyError"),
    ("train", "TrainingError"),
    ("quantize", "QuantizeError"),
)


def is_bad_input(e: BaseException) -> bool:
    """Whether E is one of BAD_INPUT_ERRORS (of the modules imported so far)."""
    for module, name in BAD_INPUT_ERRORS:
        m = sys.modules.get(f"{__package__}.{module}")
        if m is not None and isinstance(e, getattr(m, name)):
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if not is_bad_input(e):
            raise
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
