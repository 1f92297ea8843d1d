"""Run a pre-registered study one (variant, seed) unit at a time, across sessions.

A session here starts from a fresh checkout: only what is committed survives it, and a
study of ~27 hours outlives many sessions. So the study runs as units: each unit is the
frozen commit's own ``study.build_and_evaluate`` called with exactly the arguments its
``run_study`` gives that (variant, seed) — same config, same overrides, same evaluation
episodes — and its record (the dict ``run_study`` tabulates: per-episode outcomes,
provenance, checkpoint and artifact sha256), plus metrics.csv, validation.csv, the eval log,
the artifact manifest and the held-out ``validate`` / ``probe`` of its checkpoint, is written
under ``--records`` (a directory of the main checkout, committed after each session). Units
already recorded are skipped; a unit is started only if its expected duration fits before
``--deadline`` (so no session ends inside a training run). ``table`` builds the study's
table from the records with the frozen commit's ``summarise`` / ``paired`` / ``decide`` /
``markdown`` / ``plot``, as ``run_study`` would, once every unit is recorded.

Run it from the frozen checkout, so that ``monolift_train`` is the pre-registered code:

    bash scripts/frozen-run.sh de9c492 -- .venv/bin/python /work/main/scripts/study_units.py run \\
        --study hard --config models/hard.toml --seeds 0,1,2,3,4,5 --episodes 30 \\
        --out /work/main/results/hard-study --records /work/main/results/hard-study-runs \\
        --deadline 2026-12-17T05:25
    bash scripts/frozen-run.sh de9c492 -- .venv/bin/python /work/main/scripts/study_units.py table \\
        --study hard --config models/hard.toml --seeds 0,1,2,3,4,5 --episodes 30 \\
        --records /work/main/results/hard-study-runs --out /work/main/results/hard-study-result \\
        --log /work/main/results/log.jsonl
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from monolift_train import config as config_mod
from monolift_train import study as S
from monolift_train.provenance import sha256_file

# Expected minutes of a unit (build + 30x4 episodes) before any of that variant is recorded;
# afterwards the slowest recorded unit of the variant, plus 10%.
DEFAULT_MINUTES = {"rgb-only": 70, "rgbd": 85, "trikd": 105, "joint": 105}
COPIED = ["run/metrics.csv", "run/validation.csv", "run/provenance.json", "eval/episodes.jsonl",
          "artifact/manifest.json"]


HEATMAP_SUFFIX = "_heatmap"


class UnitError(RuntimeError):
    pass


def ensure_same_data(args, base, common: list[str], done: dict) -> None:
    """Before any unit trains: the data the recorded units trained on is the data here. A
    fresh checkout has no data; the frozen commit's data stage makes it (as a build would:
    the collection is seeded, and a file that holds it is kept), then its content hash must
    equal the records'."""
    data = Path(base.data.path)
    if not data.exists():
        sets = [x for a in common + ["loss.variant=rgb-only"] for x in ("--set", a)]  # no heatmaps: builds add them
        r = subprocess.run([sys.executable, "-m", "monolift_train", "data", "--config", str(args.config), *sets],
                           cwd=S.REPO)
        if r.returncode:
            raise UnitError(f"the data stage failed (exit {r.returncode})")
    want = sorted({r["data"]["content_sha256"] for r in done.values()})
    if not want:
        return
    got = h5_content_sha256(data)
    if want != [got]:
        raise UnitError(f"{data}: its demonstrations (content sha256 {got[:16]}) are not those the recorded units "
                        f"trained on ({[w[:16] for w in want]}); a unit trained on them would not pair")


def h5_content_sha256(path: Path) -> str:
    """sha256 over every dataset's name, dtype, shape and bytes, in sorted order (HDF5 file
    bytes can differ between identical collections; this does not). Heatmaps are left out:
    the data stage of a variant with a teacher adds them to the shared file, computed from
    its depth, so the demonstrations are what identifies it."""
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        names = []
        f.visititems(lambda n, o: names.append(n)
                     if isinstance(o, h5py.Dataset) and not n.endswith(HEATMAP_SUFFIX) else None)
        for n in sorted(names):
            a = np.ascontiguousarray(f[n][()])
            h.update(f"{n}|{a.dtype.str}|{a.shape}|".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def setup(args):
    if args.study not in S.STUDIES:
        raise UnitError(f"unknown study {args.study!r}; known: {sorted(S.STUDIES)}")
    table = S.STUDIES[args.study]
    seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    base = config_mod.override(config_mod.load(args.config), args.set or [])
    common = list(args.set or []) + [f"data.seed={base.data_seed}"]
    # The protocol run_study locks (OUT/protocol.json): every record carries it.
    protocol = {"study": args.study, "config": base.to_dict(), "seeds": seeds, "episodes_per_task": args.episodes,
                "variants": [[v, s] for v, s in table], "sets": list(args.set or [])}
    return table, seeds, base, common, protocol


def load_records(records: Path, protocol: dict) -> dict:
    """(variant, seed) -> record, each checked to carry this protocol."""
    got = {}
    for p in sorted(records.glob("*/record.json")):
        r = json.loads(p.read_text())
        if r.get("protocol") != protocol:
            diff = "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in config_mod.changed_keys(r.get("protocol", {}), protocol))
            raise UnitError(f"{p}: recorded under another protocol (changed: {diff})")
        got[(r["variant"], r["seed"])] = r
    return got


def expected_minutes(variant: str, done: dict, expect: dict | None = None) -> float:
    if expect and variant in expect:
        return expect[variant]
    secs = [r["seconds"] for (v, _), r in done.items() if v == variant]
    return 1.1 * max(secs) / 60 if secs else DEFAULT_MINUTES.get(variant, 100)


def parse_expect(items: list[str]) -> dict:
    out = {}
    for it in items:
        v, _, m = it.partition("=")
        try:
            out[v] = float(m)
        except ValueError:
            raise UnitError(f"--expect {it!r}: give VARIANT=MINUTES") from None
    return out


def cmd_run(args) -> None:
    table, seeds, base, common, protocol = setup(args)
    out, records = Path(args.out), Path(args.records)
    out.mkdir(parents=True, exist_ok=True)
    records.mkdir(parents=True, exist_ok=True)
    S._lock_protocol(out, protocol)
    deadline = dt.datetime.fromisoformat(args.deadline) if args.deadline else None
    expect = parse_expect(args.expect)
    compiler = str(S.REPO / "target/release/monolift-compile")
    # Seed-major: each seed's variants together, so that whatever is recorded pairs.
    units = [(v, vsets, s) for s in seeds for v, vsets in table]
    ensure_same_data(args, base, common, load_records(records, protocol))
    while True:
        done = load_records(records, protocol)
        todo = [u for u in units if (u[0], u[2]) not in done]
        if not todo:
            print(f"== units: all {len(units)} recorded under {records}", flush=True)
            return
        now = dt.datetime.now()
        fits = [u for u in todo if deadline is None
                or now + dt.timedelta(minutes=expected_minutes(u[0], done, expect)) <= deadline]
        if not fits:
            print(f"== units: {len(done)}/{len(units)} recorded; none of the {len(todo)} left fits before "
                  f"{deadline:%Y-%m-%dT%H:%M} (next {todo[0][0]} seed {todo[0][2]}, "
                  f"~{expected_minutes(todo[0][0], done, expect):.0f} min)", flush=True)
            return
        v, vsets, s = fits[0]
        run_unit(v, vsets, s, args, base, common, protocol, out, records, compiler, len(done), len(units))


def run_unit(v, vsets, s, args, base, common, protocol, out, records, compiler, n_done, n_all) -> None:
    d = out / f"{v}-seed{s}"
    t0 = time.time()
    print(f"== unit {n_done + 1}/{n_all}: {args.study} {v} seed {s} -> {d} ({dt.datetime.now():%H:%M})", flush=True)
    all_sets = common + vsets + [f"train.seed={s}"]  # run_study's arguments for this unit
    rec = S.build_and_evaluate(args.config, d, all_sets, base, args.episodes, compiler, None, None)
    seconds = round(time.time() - t0)
    extra = {}
    heldout = Path(base.data.heldout_path) if base.data.heldout_path else None
    for name, fn in (("validate", _validate), ("probe", _probe)):
        try:
            extra[name] = fn(d / "run/last.pt", heldout)
        except Exception as e:  # recorded, never fatal: the unit's outcome stands without it
            extra[name] = {"error": f"{type(e).__name__}: {e}"}
    data = Path(base.data.path)
    unit_dir = records / f"{v}-seed{s}"
    tmp = records / f".{v}-seed{s}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for rel in COPIED:
        src = d / rel
        if src.exists():
            dst = tmp / rel.replace("/", "__")
            shutil.copyfile(src, dst)
    record = {"variant": v, "seed": s, **rec, "protocol": protocol, "config_sha256": base.sha256(),
              "seconds": seconds, "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "host": platform.node(),
              "python": sys.version.split()[0],
              "data": {"path": str(data), "content_sha256": h5_content_sha256(data)},
              "heldout": ({"path": str(heldout), "content_sha256": h5_content_sha256(heldout)}
                          if heldout and heldout.exists() else None),
              **extra}
    (tmp / "record.json").write_text(json.dumps(record, indent=1) + "\n")
    shutil.rmtree(unit_dir, ignore_errors=True)
    tmp.rename(unit_dir)  # a record is whole or absent
    print(f"== unit {v} seed {s}: {seconds / 60:.0f} min; recorded in {unit_dir}", flush=True)


def _validate(ckpt: Path, heldout: Path | None) -> dict:
    from monolift_train.validate import validate
    if heldout is None or not heldout.exists():
        raise UnitError(f"no held-out file ({heldout})")
    return validate(str(ckpt), str(heldout), 64)


def _probe(ckpt: Path, heldout: Path | None) -> dict:
    from monolift_train.probe import probe
    if heldout is None or not heldout.exists():
        raise UnitError(f"no held-out file ({heldout})")
    return probe(str(ckpt), str(heldout), 4000)


def cmd_table(args) -> None:
    """The study's table from its records, as run_study's tail computes it."""
    table, seeds, base, common, protocol = setup(args)
    done = load_records(Path(args.records), protocol)
    missing = [f"{v}-seed{s}" for v, _ in table for s in seeds if (v, s) not in done]
    if missing:
        raise UnitError(f"{len(missing)} units not recorded yet: {missing}")
    data_ids = sorted({r["data"]["content_sha256"] for r in done.values()})
    if len(data_ids) != 1:
        raise UnitError(f"the units were trained on {len(data_ids)} different data sets: {data_ids}")
    runs = [{k: x for k, x in done[(v, s)].items() if k not in ("protocol",)} for v, _ in table for s in seeds]
    prov = S.provenance_check(runs, args.allow_mixed)
    order = [v for v, _ in table]
    summary = S.summarise(runs, order)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"study": args.study, "config": str(args.config), "config_sha256": base.sha256(), "seeds": seeds,
              "episodes_per_task": args.episodes, "tasks": base.data.tasks, "runs": runs, "summary": summary,
              "paired": S.paired(runs, order, seeds), "provenance": prov, "skipped": {},
              "git_commit": S._git_commit(), "seconds": sum(r["seconds"] for r in runs),
              "units": str(args.records), "data_content_sha256": data_ids[0]}
    if args.study == "hard" and all(k in result["paired"] for k in ("rgbd - rgb-only", "trikd - rgb-only", "trikd - joint")):
        result["decision"] = S.decide(result["paired"])
    (out / "study.json").write_text(json.dumps(result, indent=2))
    (out / "study.md").write_text(S.markdown(result))
    S.plot(result, out / "study.png")
    row = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "study": args.study, "command": " ".join(sys.argv),
           "config": str(args.config), "config_sha256": base.sha256(), "git_commit": result["git_commit"],
           "run_commits": prov["commits"], "mixed": prov["mixed"], "out": str(out), "units": str(args.records),
           "summary": {v: {"pooled": x["pooled"], "ci95": x["ci95"], "seed_rates": x["seed_rates"]}
                       for v, x in summary.items()},
           "paired": {k: {"mean": x["mean"], "t95": x["t95"], "bootstrap95": x["bootstrap95"],
                          "mcnemar_p": x["mcnemar"]["p"]} for k, x in result["paired"].items()},
           "runs": [{"variant": r["variant"], "seed": r["seed"], "commit": r["commit"], "clean": r["clean"],
                     "checkpoint_sha256": r["checkpoint_sha256"], "artifact_sha256": r["artifact_sha256"]}
                    for r in runs]}
    if "decision" in result:
        row["decision"] = result["decision"]
    with open(args.log, "a") as f:
        f.write(json.dumps(row) + "\n")
    print((out / "study.md").read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("run", "table"):
        s = sub.add_parser(name)
        s.add_argument("--study", default="hard")
        s.add_argument("--config", required=True)
        s.add_argument("--seeds", required=True)
        s.add_argument("--episodes", type=int, required=True)
        s.add_argument("--set", action="append", default=[])
        s.add_argument("--records", required=True, help="directory of unit records (committed)")
    r = sub.choices["run"]
    r.add_argument("--out", required=True, help="the study's working directory (checkpoints, artifacts)")
    r.add_argument("--deadline", help="start no unit expected to end after this local time (ISO 8601)")
    r.add_argument("--expect", action="append", default=[], metavar="VARIANT=MINUTES",
                   help="expected minutes of a unit of VARIANT (default: 1.1x its slowest recorded unit, which "
                   "counts any pause of the machine, else a built-in guess)")
    t = sub.choices["table"]
    t.add_argument("--out", required=True)
    t.add_argument("--log", required=True, help="results/log.jsonl to append the study's row to")
    t.add_argument("--allow-mixed", action="store_true")
    args = ap.parse_args(argv)
    try:
        (cmd_run if args.cmd == "run" else cmd_table)(args)
    except (UnitError, S.StudyError) as e:
        print(f"study_units: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
