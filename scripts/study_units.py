"""Run a pre-registered study one (variant, seed) unit at a time, across sessions.

A session here starts from a fresh checkout: only what is committed survives it, and a
study of many hours outlives many sessions. So the study runs as units: each unit is the
frozen commit's own ``study.build_and_evaluate`` called with exactly the arguments its
``run_study`` gives that (variant, seed) — same config, same overrides, same evaluation
episodes — and its record (the dict ``run_study`` tabulates: per-episode outcomes,
provenance, checkpoint and artifact sha256), plus metrics.csv, validation.csv, the eval log,
the artifact manifest and the held-out ``validate`` / ``probe`` of its checkpoint, is written
under ``--records`` (a directory of the main checkout, committed after each session). Units
already recorded are skipped; a unit is started only if its expected duration fits before
``--deadline`` (so no session ends inside a training run). ``table`` builds the study's
table from the records with the frozen commit's ``summarise`` / ``paired`` / ``decide`` /
``markdown`` / ``plot``, as ``run_study`` would, once every unit is recorded. ``look`` is a
plan's one interim look (``LOOK_ARMS``): the paired comparisons over the seeds it names, once
each of their units is recorded, and the plan's futility rule on them (``OUT/look.json``);
``run --look-seeds`` takes that look itself as soon as those units are recorded, and from then
on starts only the variants its rule lets run on.

A unit with a teacher trains longer than a session here, so with ``--carry DIR`` the session's
tail is not idle: when no unit fits, the next one's build (the frozen commit's own
``monolift-compile build``) runs until the deadline and is stopped just after a checkpoint that
lands before it; its run directory (checkpoint, metrics, provenance) is kept under
``DIR/<variant>-seed<k>/`` (committed), and the next session — on this machine or on a fresh
checkout — restores it and resumes, which the frozen trainer makes bit-identical to a run that
was never stopped (its test: kill and resume matches an uninterrupted run). With ``--carry``
a unit started because it was expected to fit is held to the deadline the same way: its build
runs under that watch, so one that would end after it after all (the machine was paused or
slower) is stopped after a checkpoint and carried, and its closed loop starts only if it is
expected to end before the deadline. While a build trains on, its run directory also goes to
the carry every ``--snapshot-every`` minutes (after a fresh checkpoint; one session entry per
session), and study-session.sh commits the records and the carry every 10 minutes, so a
session cut off by a restart loses at most that much of a build. (``carry --unit VARIANT-seedK
--seconds N`` carries a unit stopped by hand, as carry-over would have carried it.) Every record names
the machine it trained on and the precision the frozen trainer chose there; a host that would
train at another precision than the recorded units (bf16 where they ran fp32) is refused;
``MONOLIFT_NO_BF16=1`` in the environment hides bf16 from the frozen trainer here and in every
unit's processes (``no_bf16_environment``), so that it trains fp32 on torch's own kernels.

With ``--lanes K`` K units train side by side (threads of one process), each unit's processes
on cores/K threads through OMP_NUM_THREADS (the frozen trainer's ``train.threads = 0`` keeps
torch's default, so the config is the protocol's): a free lane takes the first unclaimed unit
that fits, else carries one over (a unit in progress first). The heatmaps every unit left
needs are written before the lanes start and HDF5 file locking is off for them, so the
builds' data stages, which open the shared data file read-write, find nothing to write.

It is one file (~900 lines) and imports only the frozen commit's ``monolift_train``: it runs
under that package, so nothing of this checkout's Python may leak in. Run it from the frozen
checkout, so that ``monolift_train`` is the pre-registered code:

    bash scripts/frozen-run.sh de9c492 -- .venv/bin/python /work/main/scripts/study_units.py run \\
        --study hard --config models/hard.toml --seeds 0,1,2,3,4,5 --episodes 30 \\
        --out /work/main/results/hard-study --records /work/main/results/hard-study-runs \\
        --carry /work/main/results/hard-study-carry --deadline 2026-12-17T05:25
    bash scripts/frozen-run.sh de9c492 -- .venv/bin/python /work/main/scripts/study_units.py table \\
        --study hard --config models/hard.toml --seeds 0,1,2,3,4,5 --episodes 30 \\
        --records /work/main/results/hard-study-runs --out /work/main/results/hard-study-result \\
        --log /work/main/results/log.jsonl
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime as dt
import fcntl
import hashlib
import importlib.util
import io
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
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
# Minutes of a unit whose build is complete: the closed loop (30 x 4 episodes), held-out
# validate / probe and the record.
EVAL_MINUTES = 10
# The least time left for which a carry-over starts (the data stage and a first checkpoint).
CARRY_MIN_MINUTES = 15
# This command's mark on the carry's session entries (main() renews it: one per session): a
# snapshot taken during a build is replaced by the same command's next save of that unit,
# never added to it.
RUN_ID = ""
CARRIED = ["last.pt", "config.json", "metrics.csv", "validation.csv", "provenance.json"]
# A variant's overrides may name the same seed's rgbd run (``study frozen-teacher``: a teacher
# trained first, then frozen). The frozen commit of the hard study has no such placeholder.
TEACHER_RUN = getattr(S, "RGBD_RUN", None)
# In the record of an rgbd unit that another variant distils from: its checkpoint, so that a
# later session on a fresh checkout has the teacher (sha256 checked against the record).
TEACHER_COPY = "run__last.pt"
COPIED = [
    "run/metrics.csv",
    "run/validation.csv",
    "run/provenance.json",
    "eval/episodes.jsonl",
    "artifact/manifest.json",
]


HEATMAP_SUFFIX = "_heatmap"


class UnitError(RuntimeError):
    pass


def needs_teacher(vsets: list[str]) -> bool:
    """The variant distils from its seed's rgbd unit (its overrides name ``TEACHER_RUN``)."""
    return TEACHER_RUN is not None and any(TEACHER_RUN in a for a in vsets)


def teacher_path(out: Path, s: int) -> Path:
    """Where run_study finds the rgbd run of seed ``s`` (the path it substitutes)."""
    return (out / f"rgbd-seed{s}" / "run" / "last.pt").resolve()


def unit_sets(vsets: list[str], s: int, out: Path) -> list[str]:
    """A variant's overrides for seed ``s`` as run_study gives them: the placeholder for the
    seed's rgbd run replaced by that run's checkpoint."""
    if not needs_teacher(vsets):
        return list(vsets)
    return [a.replace(TEACHER_RUN, str(teacher_path(out, s))) for a in vsets]


def ensure_teacher(s: int, out: Path, records: Path, done: dict) -> None:
    """Before a unit that distils from seed ``s``'s rgbd unit builds: that unit is recorded,
    and its checkpoint is where run_study reads it, with the sha256 its record holds;
    restored from the record's copy (a fresh checkout has none in ``out``)."""
    rec = done.get(("rgbd", s))
    if rec is None:
        raise UnitError(f"seed {s}'s rgbd unit is not recorded: nothing to distil from")
    want, dst = rec["checkpoint_sha256"], teacher_path(out, s)
    if dst.exists() and sha256_file(dst) == want:
        return
    src = records / f"rgbd-seed{s}" / TEACHER_COPY
    if not src.exists():
        raise UnitError(f"seed {s}'s teacher: {dst} is missing or other than recorded, and {src} does not exist")
    if sha256_file(src) != want:
        raise UnitError(f"{src}: its sha256 is not the checkpoint_sha256 of rgbd seed {s}'s record")
    if dst.exists():
        raise UnitError(f"{dst}: not the checkpoint rgbd seed {s}'s record holds; move it away to restore the record's")
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    print(f"== teacher: rgbd seed {s}'s checkpoint restored from {src}", flush=True)


def ensure_teachers_chosen(table, seeds: list[int], done: dict, args) -> None:
    """A variant that distils from its seed's rgbd unit needs that unit: in the units this run
    takes, or recorded. Otherwise it would wait for a unit that never runs."""
    if any(v == "rgbd" for v, _ in table):
        return
    pupils = [v for v, vsets in table if needs_teacher(vsets)]
    lacking = [s for s in seeds if ("rgbd", s) not in done]
    if pupils and lacking:
        raise UnitError(
            f"--variants {args.variants}: {pupils} distil from their seed's rgbd unit, which --variants "
            f"leaves out and which is not recorded for seed(s) {lacking}"
        )


def ensure_same_data(args, base, common: list[str], done: dict) -> None:
    """Before any unit trains: the data (and held-out data) the recorded units trained on is
    the data here. A fresh checkout has neither; the frozen commit's data stage makes them (as
    a build would: the collection is seeded, and a file that holds it is kept), then their
    content hashes must equal the records'. The stage runs here, before the lanes, whenever
    one of the two files is missing (a session cut off between them left only the first):
    otherwise each lane's build would collect the missing one into the same file at once."""
    data = Path(base.data.path)
    heldout = Path(base.data.heldout_path) if base.data.heldout_path else None
    if any(p is not None and not p.exists() for p in (data, heldout)):
        sets = [x for a in common + ["loss.variant=rgb-only"] for x in ("--set", a)]  # no heatmaps: builds add them
        r = subprocess.run(
            [sys.executable, "-m", "monolift_train", "data", "--config", str(args.config), *sets], cwd=S.REPO
        )
        if r.returncode:
            raise UnitError(f"the data stage failed (exit {r.returncode})")
    for what, path, key in (("demonstrations", data, "data"), ("held-out demonstrations", heldout, "heldout")):
        want = sorted({(r.get(key) or {}).get("content_sha256") for r in done.values()} - {None})
        if not want or path is None:
            continue
        got = h5_content_sha256(path)
        if want != [got]:
            raise UnitError(
                f"{path}: its {what} (content sha256 {got[:16]}) are not those of the recorded units "
                f"({[w[:16] for w in want]}); a unit run on them would not pair"
            )


def h5_content_sha256(path: Path) -> str:
    """sha256 over every dataset's name, dtype, shape and bytes, in sorted order (HDF5 file
    bytes can differ between identical collections; this does not). Heatmaps are left out:
    the data stage of a variant with a teacher adds them to the shared file, computed from
    its depth, so the demonstrations are what identifies it."""
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        names = []
        f.visititems(
            lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) and not n.endswith(HEATMAP_SUFFIX) else None
        )
        for n in sorted(names):
            a = np.ascontiguousarray(f[n][()])
            h.update(f"{n}|{a.dtype.str}|{a.shape}|".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def setup(args):
    if args.study not in S.STUDIES:
        raise UnitError(f"unknown study {args.study!r}; known: {sorted(S.STUDIES)}")
    full = S.STUDIES[args.study]
    table = full
    if getattr(args, "variants", None):
        want = [x.strip() for x in args.variants.split(",") if x.strip()]
        unknown = [v for v in want if v not in dict(full)]
        if unknown or not want:
            raise UnitError(
                f"--variants {args.variants!r}: {'unknown ' + str(unknown) if unknown else 'none named'}; "
                f"{args.study} has {[v for v, _ in full]}"
            )
        table = [(v, x) for v, x in full if v in want]
    seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    base = config_mod.override(config_mod.load(args.config), args.set or [])
    common = list(args.set or []) + [f"data.seed={base.data_seed}"]
    # The protocol run_study locks (OUT/protocol.json): every record carries it. It names the
    # study's whole table: --variants only chooses which of its units a command takes, so a
    # unit recorded under a subset pairs with one recorded under the whole table.
    protocol = {
        "study": args.study,
        "config": base.to_dict(),
        "seeds": seeds,
        "episodes_per_task": args.episodes,
        "variants": [[v, s] for v, s in full],
        "sets": list(args.set or []),
    }
    return table, seeds, base, common, protocol


def load_records(records: Path, protocol: dict) -> dict:
    """(variant, seed) -> record, each checked to carry this protocol."""
    return _load_units(records, "record.json", "recorded", protocol)


def _load_units(top: Path, name: str, how: str, protocol: dict) -> dict:
    """(variant, seed) -> the JSON of every ``top/*/name``, each checked to carry ``protocol``;
    not the ``.<unit>.tmp`` directories one is written in (another lane may be writing it)."""
    got = {}
    for p in sorted(top.glob(f"*/{name}")):
        if p.parent.name.startswith("."):
            continue
        r = json.loads(p.read_text())
        if r.get("protocol") != protocol:
            diff = "; ".join(
                f"{k}: {a!r} -> {b!r}" for k, a, b in config_mod.changed_keys(r.get("protocol", {}), protocol)
            )
            raise UnitError(f"{p}: {how} under another protocol (changed: {diff})")
        got[(r["variant"], r["seed"])] = r
    return got


def expected_minutes(variant: str, done: dict, expect: dict | None = None) -> float:
    if expect and variant in expect:
        return expect[variant]
    secs = [r["seconds"] for (v, _), r in done.items() if v == variant]
    return 1.1 * max(secs) / 60 if secs else DEFAULT_MINUTES.get(variant, 100)


def unit_minutes(variant: str, d: Path, steps: int, done: dict, expect: dict | None = None) -> float:
    """What is left of a unit whose working directory is ``d``: the closed loop alone once
    it is built, else the untrained fraction of its training on top of that."""
    if (d / ".stamps/package").exists():
        return EVAL_MINUTES
    ck = d / "run/last.pt"
    return minutes_left(variant, checkpoint_step(ck) if ck.exists() else 0, steps, done, expect)


def minutes_left(variant: str, step: int, steps: int, done: dict, expect: dict | None = None) -> float:
    """A unit trained to ``step`` of ``steps``: the closed loop, and the untrained fraction of
    the rest of its expected minutes."""
    trained = min(step / steps, 1.0) if steps else 0.0
    return EVAL_MINUTES + max(expected_minutes(variant, done, expect) - EVAL_MINUTES, 0.0) * (1.0 - trained)


def checkpoint_step(path: Path) -> int:
    from monolift_train import checkpoint as ckpt_io

    return int(ckpt_io.load(path)["step"])


# Environment variables that limit the CPU kernels torch uses (oneDNN's ISA, ATen's dispatch),
# or hide bf16 from the frozen trainer (MONOLIFT_NO_BF16: no_bf16_environment).
ISA_LIMITS = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY", "MONOLIFT_NO_BF16")
NO_BF16 = Path(__file__).resolve().parent / "no_bf16"


def no_bf16_environment() -> bool:
    """With MONOLIFT_NO_BF16=1, hide bf16 from the frozen trainer here and in every process a
    unit starts, leaving torch's kernels alone (``no_bf16/sitecustomize.py``): the directory goes
    first on PYTHONPATH for the children, and the same hook runs in this process. Where oneDNN
    counts the CPU as bf16-capable (any AVX-512) the trainer then trains fp32 on oneDNN's
    AVX-512 fp32 kernels, instead of on the AVX2 ones that ONEDNN_MAX_CPU_ISA=AVX2 leaves."""
    v = os.environ.get("MONOLIFT_NO_BF16", "0")
    if v == "0":
        return False
    if v != "1":
        raise UnitError(f"MONOLIFT_NO_BF16={v!r}: give 1 (hide bf16 from the frozen trainer) or 0")
    parts = [x for x in os.environ.get("PYTHONPATH", "").split(os.pathsep) if x and x != str(NO_BF16)]
    os.environ["PYTHONPATH"] = os.pathsep.join([str(NO_BF16), *parts])
    spec = importlib.util.spec_from_file_location("monolift_no_bf16", NO_BF16 / "sitecustomize.py")
    spec.loader.exec_module(importlib.util.module_from_spec(spec))  # the hook, in this process
    return True


def machine_facts(base) -> dict:
    """The machine a unit trains on, and the precision the frozen trainer resolves there
    (``train.precision`` falls back to fp32 where the device has no bf16)."""
    import torch

    from monolift_train import train as T

    dev = T.select_device(base.train.device)
    bf16 = bool(T.bf16_supported(dev))
    with contextlib.redirect_stderr(io.StringIO()):  # the fallback's warning line: said below instead
        precision = T.resolve_precision(base, dev, supported=lambda _d: bf16)
    cpu = platform.processor()
    with contextlib.suppress(OSError):
        cpu = next(
            (
                ln.split(":", 1)[1].strip()
                for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")
            ),
            cpu,
        )
    return {
        "node": platform.node(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "isa": torch.backends.cpu.get_cpu_capability(),
        "device": str(dev),
        "bf16": bf16,
        "precision": precision,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "preload": os.environ.get("LD_PRELOAD") or None,
        # what narrows the kernels torch picks here or hides bf16 (ONEDNN_MAX_CPU_ISA=AVX2 and
        # MONOLIFT_NO_BF16=1 both take bf16 away; only the first narrows the fp32 kernels too)
        "isa_limits": {k: os.environ[k] for k in ISA_LIMITS if os.environ.get(k)} or None,
    }


def check_machine(here: dict, done: dict, carried: dict) -> None:
    """A unit trained here must train at the precision of every recorded or carried one."""
    missing = [f"{v}-seed{s}" for (v, s), r in done.items() if "machine" not in r]
    if missing:
        raise UnitError(
            f"records without the machine they trained on: {missing} (`study_units.py machine` "
            "adds it, with the evidence)"
        )
    seen = {f"{v}-seed{s}": r["machine"]["precision"] for (v, s), r in done.items()}
    seen.update(
        {f"{v}-seed{s} (carried)": x["machine"]["precision"] for (v, s), m in carried.items() for x in m["sessions"]}
    )
    other = {k: p for k, p in seen.items() if p != here["precision"]}
    if other:
        raise UnitError(
            f"this host would train at {here['precision']} ({here['cpu']}; bf16 "
            f"{'yes' if here['bf16'] else 'no'}) but these units trained at another precision: "
            f"{other}; a unit trained here would not be the protocol they ran"
            + (
                " (MONOLIFT_NO_BF16=1 in the environment hides bf16 from the frozen trainer, which then "
                "trains fp32 on torch's own kernels; ONEDNN_MAX_CPU_ISA=AVX2 does it by limiting oneDNN "
                "to its AVX2 kernels, slower)"
                if here["precision"] == "bf16"
                else ""
            )
        )


def parse_expect(items: list[str]) -> dict:
    out = {}
    for it in items:
        v, _, m = it.partition("=")
        try:
            out[v] = float(m)
        except ValueError:
            raise UnitError(f"--expect {it!r}: give VARIANT=MINUTES") from None
    return out


def local_time(iso: str) -> dt.datetime:
    """``--deadline``: ISO 8601, local time; one with an offset (``…Z``, ``…+01:00``) is
    converted to local time (the clocks it is compared with are naive local time)."""
    try:
        t = dt.datetime.fromisoformat(iso)
    except ValueError:
        raise UnitError(f"--deadline {iso}: not an ISO 8601 time (e.g. 2026-12-25T09:13)") from None
    return t.astimezone().replace(tzinfo=None) if t.tzinfo else t


@contextlib.contextmanager
def sole_run(records: Path):
    """Held for the whole of ``run``: one run per study at a time. A second run of the same
    records (a session script started twice; a study's own session chained into while another
    of its sessions runs) would claim the same units into the same directories; it is refused
    at once, naming the pid that holds the study. Beside the records, so it is never committed."""
    records.parent.mkdir(parents=True, exist_ok=True)
    with open(records.parent / f".{records.name}.run.lock", "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            who = f.read().strip() or "another process"
            raise UnitError(
                f"{records}: another study_units.py run of this study is running ({who}); "
                f"one at a time (it claims the same units)"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {platform.node()}, since {time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def cmd_run(args) -> None:
    with sole_run(Path(args.records)):
        _run(args)


def _run(args) -> None:
    table, seeds, base, common, protocol = setup(args)
    out, records = Path(args.out), Path(args.records)
    carry = Path(args.carry) if args.carry else None
    out.mkdir(parents=True, exist_ok=True)
    records.mkdir(parents=True, exist_ok=True)
    S._lock_protocol(out, protocol)
    deadline = local_time(args.deadline) if args.deadline else None
    expect = parse_expect(args.expect)
    if args.lanes < 1:
        raise UnitError(f"--lanes {args.lanes}: give 1 or more")
    if args.lanes > 1:
        threads = lane_environment(args.lanes)
        print(
            f"== lanes: {args.lanes} units side by side, {threads} thread(s) each "
            "(OMP_NUM_THREADS; HDF5 file locking off: the shared data is only read)",
            flush=True,
        )
    if args.preload:
        if not Path(args.preload).is_file():
            raise UnitError(f"--preload {args.preload}: no such library (Debian: libtcmalloc-minimal4)")
        os.environ["LD_PRELOAD"] = " ".join(x for x in (args.preload, os.environ.get("LD_PRELOAD")) if x)
        print(f"== preload: {args.preload} in every unit's processes (LD_PRELOAD)", flush=True)
    compiler = args.compiler or str(S.REPO / "target/release/monolift-compile")
    here = machine_facts(base)
    print(
        f"== machine: {here['cpu']} ({here['cores']} cores, {here['isa']}, bf16 {'yes' if here['bf16'] else 'no'}): "
        f"trains at {here['precision']}, {here['threads']} thread(s) per unit"
        + (f" (limited by {here['isa_limits']})" if here["isa_limits"] else ""),
        flush=True,
    )
    look = look_seeds_of(args, seeds) if args.look_seeds else None
    look_out = Path(args.look_out) if args.look_out else None
    if look is not None:
        if look_out is None:
            raise UnitError("--look-seeds needs --look-out (where look.json goes)")
        look_taken(look_out, look)  # taken at other seeds: refused
    carried = load_carry(carry, protocol) if carry else {}
    check_machine(here, load_records(records, protocol), carried)
    ensure_teachers_chosen(table, seeds, load_records(records, protocol), args)
    # Seed-major: each seed's variants together, so that whatever is recorded pairs.
    units = [(v, vsets, s) for s in seeds for v, vsets in table]
    ensure_same_data(args, base, common, load_records(records, protocol))
    for (v, s), meta in carried.items():
        restore_carry(meta, carry / f"{v}-seed{s}", out / f"{v}-seed{s}")
    if args.lanes > 1:
        done = load_records(records, protocol)
        prewrite_heatmaps(base, [unit_sets(vs, s, out) for v, vs, s in units if (v, s) not in done])
    claimed: set = set()
    lock = threading.Lock()

    def look_allows(done: dict) -> set | None:
        """With --look-seeds: the variants the plan's look lets start after its seeds (None:
        every one, before the look). The look is taken here, under the lanes' lock, as soon as
        every unit of its seeds (the whole table's) is recorded."""
        if look is None:
            return None
        res = look_taken(look_out, look)
        if res is None:
            full = S.STUDIES[args.study]
            if any((v, s) not in done for s in look for v, _ in full):
                return None
            print(f"== look: every unit of seeds {look} is recorded; the plan's one look:", flush=True)
            print(take_look(args.study, full, seeds, look, done, look_out), flush=True)
            res = look_taken(look_out, look)
        return set(res["variants_next"])

    def next_unit():
        """(what, unit) for a free lane, under ``lock``: ("run", u) for the first unit expected
        to end before the deadline; else ("carry", u) for the unit to build until it (one
        already in progress first); else (None, why it stops)."""
        done = load_records(records, protocol)
        allowed = look_allows(done)
        stopped = sorted({v for v, _ in table} - allowed) if allowed is not None else []
        left_all = [
            u
            for u in units
            if (u[0], u[2]) not in done
            and (u[0], u[2]) not in claimed
            and (u[0] not in stopped or u[2] in look)  # the look's seeds are all recorded by then
        ]
        # a unit that distils from its seed's rgbd unit waits until that one is recorded
        todo = [u for u in left_all if not needs_teacher(u[1]) or ("rgbd", u[2]) in done]
        if look is not None and allowed is None:
            # Before the look, its seeds' units come first, carried over if none fits: the look
            # waits on them, and a unit of a later seed may belong to an arm the look stops. A
            # later seed's unit takes a lane only when none of the look's seeds' units can.
            todo = [u for u in todo if u[2] in look] or todo
        if not todo:
            busy = f"; {len(claimed)} in the other lanes" if claimed else ""
            wait = f"; {len(left_all)} wait for their seed's rgbd unit" if left_all else ""
            halt = f"; the look stopped {', '.join(stopped)} ({look_out / 'look.md'})" if stopped else ""
            return None, (
                f"== units: {len(done)}/{len(units)} recorded under {records}{busy}{wait}{halt}; "
                "none left for this lane"
            )
        now = dt.datetime.now()
        left = {(v, s): unit_minutes(v, out / f"{v}-seed{s}", base.train.steps, done, expect) for v, _, s in todo}
        fits = [u for u in todo if deadline is None or now + dt.timedelta(minutes=left[u[0], u[2]]) <= deadline]
        if fits:
            return "run", fits[0]
        started = [u for u in todo if (out / f"{u[0]}-seed{u[2]}/run/last.pt").exists()]
        v, vsets, s = (started or todo)[0]
        print(
            f"== units: {len(done)}/{len(units)} recorded; none of the {len(todo)} left fits before "
            f"{deadline:%Y-%m-%dT%H:%M} (next {v} seed {s}, ~{left[v, s]:.0f} min)",
            flush=True,
        )
        if carry is None:
            return None, None
        if (out / f"{v}-seed{s}/.stamps/package").exists():
            return None, f"== carry-over: {v} seed {s} is built; its closed loop waits for the next session"
        if now + dt.timedelta(minutes=CARRY_MIN_MINUTES) > deadline:
            return None, f"== carry-over: under {CARRY_MIN_MINUTES} min left; nothing more starts"
        return "carry", (v, vsets, s)

    def halted(v) -> bool:
        """Has the look, taken while this unit of a later seed trained (in another lane),
        stopped its variant? (No unit of the look's seeds is in progress when it is taken.)"""
        if look is None:
            return False
        res = look_taken(look_out, look)
        return res is not None and v not in res["variants_next"]

    def build(v, vsets, s, fits: bool) -> bool:
        return carry_over(
            v,
            vsets,
            s,
            args,
            base,
            common,
            protocol,
            out,
            carry,
            deadline,
            here,
            compiler,
            poll=args.poll,
            fits=fits,
            halt=(lambda: halted(v)) if look is not None else None,
        )

    def record(v, vsets, s, built_here: bool) -> None:
        n_done = len(load_records(records, protocol))
        run_unit(
            v,
            vsets,
            s,
            args,
            base,
            common,
            protocol,
            out,
            records,
            carry,
            compiler,
            here,
            n_done,
            len(units),
            built_here,
        )

    def lane() -> None:
        while True:
            with lock:
                what, u = next_unit()
                if what is None:
                    if u:
                        print(u, flush=True)
                    return
                claimed.add((u[0], u[2]))
            v, vsets, s = u
            if needs_teacher(vsets):
                ensure_teacher(s, out, records, load_records(records, protocol))
            held = what == "run" and carry is not None and deadline is not None
            # a unit that fits is held to the deadline too: an estimate can run short
            if (what == "carry" or held) and not build(v, vsets, s, fits=held):
                if halted(v):  # the look stopped its arm: carried, and this lane takes another unit
                    continue  # (it stays claimed: nothing starts it again here)
                return  # stopped at the deadline; its run directory is in the carry (and stays claimed)
            if what != "carry":
                if held and dt.datetime.now() + dt.timedelta(minutes=EVAL_MINUTES) > deadline:
                    print(
                        f"== unit {v} seed {s}: built (carried); its closed loop (~{EVAL_MINUTES} min) "
                        "would end after the deadline and waits for the next session",
                        flush=True,
                    )
                    return
                record(v, vsets, s, built_here=held)
            with lock:
                claimed.discard((v, s))

    if args.lanes == 1:
        lane()
        return
    errors: list[BaseException] = []

    def guarded() -> None:
        try:
            lane()
        except BaseException as e:  # noqa: BLE001 - re-raised in the main thread below
            errors.append(e)

    workers = [threading.Thread(target=guarded, name=f"lane-{i}") for i in range(args.lanes)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    if errors:
        raise errors[0]


def lane_environment(lanes: int) -> int:
    """The environment of ``lanes`` units side by side: each unit's processes (trainer,
    exporter, evaluation) get an equal share of the cores through OMP_NUM_THREADS, which the
    frozen trainer keeps (``train.threads = 0``: torch's default), so the config and its hash
    are the protocol's; and HDF5 file locking is off, as two units open the shared data file
    at once (each build's data stage opens it read-write and, with every heatmap written
    before the lanes start, writes nothing: its bytes are unchanged)."""
    import torch

    threads = max((os.cpu_count() or 1) // lanes, 1)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[k] = str(threads)
    os.environ["HDF5_USE_FILE_LOCKING"] = "FALSE"
    torch.set_num_threads(threads)  # validate / probe run in this process
    return threads


def prewrite_heatmaps(base, todo_sets: list[list[str]]) -> None:
    """Every heatmap a unit left to run needs, written now, before any lane starts: the data
    stage of a variant with a teacher writes them into the shared data and held-out files,
    and two of those at once would write the same file. The frozen commit's own stage
    (``write_heatmaps``, seeded from the simulator's depth), as the first build would run it."""
    try:
        from monolift_train.data import write_heatmaps  # the frozen commit's layout
    except ImportError:
        from monolift_train.heatmaps import write_heatmaps  # this checkout's (its tests)

    for vsets in todo_sets:
        cfg = config_mod.override(base, vsets)
        if not getattr(cfg.loss, "needs_heatmaps", cfg.loss.has_teacher):
            continue
        depth_range = getattr(cfg.data, "heatmap_range", None)  # (none in the hard study's commit)
        for p in (cfg.data.path, cfg.data.heldout_path):
            if p and Path(p).exists():
                if depth_range:
                    n = write_heatmaps(p, cfg.data.camera, cfg.data.depth_source, depth_range)
                else:
                    n = write_heatmaps(p, cfg.data.camera, cfg.data.depth_source)
                if n:
                    print(f"== lanes: heatmaps written for {n} demos of {p}", flush=True)
        return  # one teacher variant's sets decide the heatmaps (the depth source is the config's)


def build_command(config_path, d: Path, all_sets: list[str], compiler: str) -> list[str]:
    """The build that the frozen ``build_and_evaluate`` runs for a unit (test: the same)."""
    cmd = [compiler, "build", "--config", str(config_path), "--out", str(d)]
    for a in all_sets:
        cmd += ["--set", a]
    return cmd


def stop_due(now: float, end: float, saves: list[float], fresh: bool) -> bool:
    """Stop training now? At the deadline; or just after a checkpoint (``fresh``) if the next
    one, as far apart as the last two, would land after it. ``saves`` are the checkpoints'
    times on the training clock (:func:`trained_seconds`): only their differences count."""
    if now >= end:
        return True
    return fresh and len(saves) >= 2 and now + (saves[-1] - saves[-2]) > end


def trained_seconds(gap: float, poll: float) -> float:
    """The part of one poll interval of :func:`carry_over` its unit trained in. A gap of more
    than 3 polls means the driver was stopped together with its unit (``study-paused.sh``
    stops the session's process group and the builds'), so only one poll counts: the interval
    between two checkpoints then leaves the pause out, and a long pause no longer makes the
    next checkpoint look too late (on 2026-12-20 a 45-minute pause stopped both lanes an hour
    before their deadline)."""
    return gap if gap <= 3 * poll else poll


def carry_over(
    v,
    vsets,
    s,
    args,
    base,
    common,
    protocol,
    out,
    carry,
    deadline,
    here,
    compiler,
    poll: float = 5.0,
    fits=False,
    halt=None,
) -> bool:
    """Build the unit (train, export, package: no closed loop) until ``deadline``; training is
    stopped just after the last checkpoint expected to land before it (SIGKILL: the frozen
    trainer resumes a killed run to the bytes of an uninterrupted one), never inside the data
    stage (which writes the shared data file) or after training. The run directory goes to the
    carry. True if the build ended by itself. ``fits``: a unit expected to end before the
    deadline, whose build is only watched (what it prints says so). ``halt``: asked just after
    each checkpoint; True stops the build there too (a unit of an arm the look stopped while
    it trained), carried as at the deadline."""
    d = out / f"{v}-seed{s}"
    ck, stamps = d / "run/last.pt", d / ".stamps"
    cmd = build_command(args.config, d, common + unit_sets(vsets, s, out) + [f"train.seed={s}"], compiler)
    end = deadline.timestamp()
    print(
        f"== {'build' if fits else 'carry-over'}: {args.study} {v} seed {s} -> {d}, "
        f"{'held to' if fits else 'until'} {deadline:%H:%M} (stopped after the last checkpoint that lands "
        f"before it{', if it runs late' if fits else ''})",
        flush=True,
    )
    t0 = time.time()
    proc = subprocess.Popen(cmd, cwd=S.REPO, start_new_session=True)
    seen, saves, stopped, halted = _mtime(ck), [], False, False
    every, last_snap = 60 * (getattr(args, "snapshot_every", 0) or 0), t0
    trained, last = 0.0, time.time()  # the training clock: wall time less the pauses
    while proc.poll() is None:
        time.sleep(poll)
        now = time.time()
        trained += trained_seconds(now - last, poll)
        last = now
        m = _mtime(ck)
        fresh = m is not None and m != seen
        if fresh:
            seen = m
            saves.append(trained)
        if not (stamps / "data").exists() or (stamps / "train").exists():
            continue  # the data stage, or training is over: let the stage end
        halted = fresh and halt is not None and halt()
        if halted or stop_due(now, end, saves, fresh):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            stopped = True
        elif fresh and every and now - last_snap >= every:  # the build trains on: keep what it has
            last_snap = now
            snap = save_carry(carry, v, s, d, base, protocol, round(now - t0), here, snapshot=True)
            if snap:
                print(f"== snapshot: {v} seed {s} at step {snap['step']} kept in {carry / d.name}", flush=True)
    seconds = round(time.time() - t0)
    if proc.returncode and not stopped:
        raise UnitError(f"{d.name}: build failed (exit {proc.returncode}): {' '.join(cmd)}")
    meta = save_carry(carry, v, s, d, base, protocol, seconds, here)
    state = "stopped by the look" if halted else "stopped" if stopped else "built"
    if meta is None:
        print(f"== carry-over: {v} seed {s} {state} before its first checkpoint; nothing to carry", flush=True)
    else:
        print(
            f"== carry-over: {v} seed {s} {state} at step {meta['step']}/{base.train.steps} after "
            f"{seconds / 60:.0f} min; run directory kept in {carry / f'{v}-seed{s}'}",
            flush=True,
        )
    return not stopped


def _mtime(p: Path) -> float | None:
    try:
        return p.stat().st_mtime_ns
    except FileNotFoundError:
        return None


def load_carry(carry: Path, protocol: dict) -> dict:
    """(variant, seed) -> carry.json of each unit in progress, checked to carry this protocol."""
    return _load_units(carry, "carry.json", "carried", protocol)


@contextlib.contextmanager
def carry_lock(carry: Path):
    """Held while the carry or the records change (a swap of a carried unit; a record and the
    removal of its carry): the session's committer takes it too (scripts/study-commit.sh),
    so no commit sees a unit half moved. Beside the carry, so it is never committed."""
    carry.parent.mkdir(parents=True, exist_ok=True)
    with open(carry.parent / f".{carry.name}.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def save_carry(
    carry: Path, v, s, d: Path, base, protocol, seconds: int, here: dict, snapshot: bool = False
) -> dict | None:
    """The unit's run directory into ``carry/<v>-seed<s>/`` (whole or not at all), with the
    sessions that trained it so far. ``snapshot``: taken while the build runs on (its last
    checkpoint and what the trainer drops on resume), so that a session cut off mid-build
    loses only what came after it; the same command's next save of the unit replaces its entry."""
    run = d / "run"
    if not (run / "last.pt").exists():
        return None
    dst = carry / f"{v}-seed{s}"
    prev = json.loads((dst / "carry.json").read_text()) if (dst / "carry.json").exists() else None
    # this command's snapshots of the unit are replaced; a build of it that ended earlier in
    # this command (a carry-over that finished, then the build held to the deadline) stays
    before = [x for x in (prev["sessions"] if prev else []) if not (x.get("run_id") == RUN_ID and x.get("snapshot"))]
    step = checkpoint_step(run / "last.pt")
    tmp = carry / f".{v}-seed{s}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in CARRIED:
        if (run / name).exists():
            shutil.copyfile(run / name, tmp / name)
    meta = {
        "variant": v,
        "seed": s,
        "step": step,
        "steps": base.train.steps,
        "protocol": protocol,
        "config_sha256": base.sha256(),
        "last_pt_sha256": sha256_file(tmp / "last.pt"),
        "sessions": before
        + [
            {
                "ended": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "step": step,
                "seconds": seconds,
                "machine": here,
                "run_id": RUN_ID,
                **({"snapshot": True} if snapshot else {}),
            }
        ],
    }
    (tmp / "carry.json").write_text(json.dumps(meta, indent=1) + "\n")
    with carry_lock(carry):
        shutil.rmtree(dst, ignore_errors=True)
        tmp.rename(dst)
    return meta


def restore_carry(meta: dict, src: Path, d: Path) -> None:
    """A carried run directory back into the working directory, unless the one here is as far."""
    ck = d / "run/last.pt"
    here = checkpoint_step(ck) if ck.exists() else None
    name = f"{meta['variant']} seed {meta['seed']}"
    if here is not None and here >= meta["step"]:
        print(f"== carry: {name} is at step {here} here (carried: {meta['step']}); kept", flush=True)
        return
    if sha256_file(src / "last.pt") != meta["last_pt_sha256"]:
        raise UnitError(f"{src / 'last.pt'}: its sha256 is not the one carry.json recorded")
    (d / "run").mkdir(parents=True, exist_ok=True)
    for f in CARRIED:
        if (src / f).exists():
            shutil.copyfile(src / f, d / "run" / f)
        else:
            (d / "run" / f).unlink(missing_ok=True)
    print(f"== carry: {name} restored at step {meta['step']}/{meta['steps']} from {src}", flush=True)


def run_unit(
    v, vsets, s, args, base, common, protocol, out, records, carry, compiler, here, n_done, n_all, built_here=False
) -> None:
    """Build (what is not built yet), closed loop, held-out validate / probe, and the record.
    ``built_here``: carry_over built it just now in this session, and its carry's entries of
    this command (``RUN_ID``) are this session's builds, which this session's entry then includes."""
    d = out / f"{v}-seed{s}"
    carried = carry / f"{v}-seed{s}" if carry else None
    before = (
        json.loads((carried / "carry.json").read_text())["sessions"]
        if carried and (carried / "carry.json").exists()
        else []
    )
    # this session's builds (a carry-over that ended by itself, then the build held to the
    # deadline) are its one entry, with the closed loop
    mine = [x for x in before if built_here and x.get("run_id") == RUN_ID]
    before = [x for x in before if x not in mine]
    built = sum(x["seconds"] for x in mine)
    t0 = time.time() - built
    print(f"== unit {n_done + 1}/{n_all}: {args.study} {v} seed {s} -> {d} ({dt.datetime.now():%H:%M})", flush=True)
    all_sets = common + unit_sets(vsets, s, out) + [f"train.seed={s}"]  # run_study's arguments for this unit
    rec = S.build_and_evaluate(args.config, d, all_sets, base, args.episodes, compiler, None, None)
    seconds = round(time.time() - t0)
    sessions = before + [
        {"ended": time.strftime("%Y-%m-%dT%H:%M:%S"), "step": base.train.steps, "seconds": seconds, "machine": here}
    ]
    seconds = sum(x["seconds"] for x in sessions)  # every session's part, stopped work included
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
    if v == "rgbd" and any(needs_teacher(vs) for _, vs in S.STUDIES[args.study]):
        shutil.copyfile(d / "run/last.pt", tmp / TEACHER_COPY)  # the teacher of this seed's distillation
    record = {
        "variant": v,
        "seed": s,
        **rec,
        "protocol": protocol,
        "config_sha256": base.sha256(),
        "seconds": seconds,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "host": platform.node(),
        "python": sys.version.split()[0],
        "machine": here,
        "sessions": sessions,
        "data": {"path": str(data), "content_sha256": h5_content_sha256(data)},
        "heldout": (
            {"path": str(heldout), "content_sha256": h5_content_sha256(heldout)}
            if heldout and heldout.exists()
            else None
        ),
        **extra,
    }
    (tmp / "record.json").write_text(json.dumps(record, indent=1) + "\n")
    with carry_lock(carry) if carry else contextlib.nullcontext():
        shutil.rmtree(unit_dir, ignore_errors=True)
        tmp.rename(unit_dir)  # a record is whole or absent
        if carried:
            shutil.rmtree(carried, ignore_errors=True)  # recorded: nothing is in progress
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


def table_parts(args, table, seeds: list[int]) -> tuple[list, list[int], dict | None, list]:
    """What ``table`` reports: (variants, seeds) of the table over the protocol's seeds; the
    look's stop, if ``--look-out`` names a look that stopped a variant: {"look": its look.json,
    "variants": those it stopped, "seeds": the look's}; and the units reported apart, the
    stopped variants' and the reference's on the look's seeds (the plan reports a stopped arm
    there as it stands). A look that stopped every arm leaves the look's seeds alone: every
    variant is reported there, and nothing apart."""
    if not getattr(args, "look_out", None):
        return table, seeds, None, []
    p = Path(args.look_out) / "look.json"
    if not p.exists():
        raise UnitError(f"{p}: no look was taken there")
    res = json.loads(p.read_text())
    if res.get("study") != args.study or res.get("seeds") != seeds:
        raise UnitError(f"{p}: the look of study {res.get('study')!r} on seeds {res.get('seeds')}, not this one")
    stopped = [v for v, _ in table if v not in res["variants_next"] and v != "rgb-only"]  # the arms
    if not stopped:
        return table, seeds, None, []
    look = res["look_seeds"]
    stop = {"look": str(p), "time": res["time"], "variants": stopped, "seeds": look}
    if not res["variants_next"]:  # every arm stopped, and with them the reference's later seeds
        return table, look, stop, []
    apart = [(v, s) for v in ["rgb-only", *stopped] for s in look]
    return [(v, x) for v, x in table if v not in stopped], seeds, stop, apart


def _runs(done: dict, units: list[tuple[str, int]]) -> list[dict]:
    return [{k: x for k, x in done[u].items() if k not in ("protocol",)} for u in units]


def _log_stats(r: dict) -> dict:
    """A table's figures as results/log.jsonl keeps them."""
    return {
        "summary": {
            v: {"pooled": x["pooled"], "ci95": x["ci95"], "seed_rates": x["seed_rates"]}
            for v, x in r["summary"].items()
        },
        "paired": {
            k: {"mean": x["mean"], "t95": x["t95"], "bootstrap95": x["bootstrap95"], "mcnemar_p": x["mcnemar"]["p"]}
            for k, x in r["paired"].items()
        },
    }


def stopped_markdown(r: dict) -> str:
    """The section on what the plan's look stopped: named, and reported on the look's seeds."""
    st = r["stopped_at_look"]
    names, at = ", ".join(st["variants"]), ", ".join(map(str, st["seeds"]))
    lines = [
        "",
        f"## Stopped at the look: {names}",
        "",
        f"The plan's one look ({st['look']}, taken {st['time']}) stopped {names}: from then on no unit of "
        f"it started. As the plan says, a stopped arm is reported on the look's seeds ({at}) as it stands, "
        "and it cannot win.",
    ]
    if "summary" not in st:  # every arm stopped: the table above is on the look's seeds
        lines += ["", f"The table above is on the look's seeds ({at}) alone."]
        return "\n".join(lines) + "\n"
    sub = {k: r[k] for k in ("study", "config", "config_sha256", "git_commit", "episodes_per_task")}
    sub.update(seeds=st["seeds"], summary=st["summary"], paired=st["paired"])
    return "\n".join(lines) + "\n\n" + S.markdown(sub)


def cmd_table(args) -> None:
    """The study's table from its records, as run_study's tail computes it; with ``--look-out``,
    a variant the plan's look stopped is reported on the look's seeds, apart."""
    table, seeds, base, common, protocol = setup(args)
    done = load_records(Path(args.records), protocol)
    shown, shown_seeds, stop, apart = table_parts(args, table, seeds)
    units = [(v, s) for v, _ in shown for s in shown_seeds]
    every = list(dict.fromkeys(units + apart))
    missing = [f"{v}-seed{s}" for v, s in every if (v, s) not in done]
    if missing:
        hint = " (a variant the plan's look stopped: give --look-out)" if args.study in LOOK_ARMS and not stop else ""
        raise UnitError(f"{len(missing)} units not recorded yet: {missing}{hint}")
    recs = {u: done[u] for u in every}
    no_machine = sorted(f"{v}-seed{s}" for (v, s), r in recs.items() if "machine" not in r)
    if no_machine:
        raise UnitError(f"records without the machine they trained on: {no_machine}")
    precisions = sorted({x["machine"]["precision"] for r in recs.values() for x in [r, *r.get("sessions", [])]})
    if len(precisions) != 1:
        raise UnitError(f"the units trained at {len(precisions)} precisions: {precisions}")
    data_ids = sorted({r["data"]["content_sha256"] for r in recs.values()})
    if len(data_ids) != 1:
        raise UnitError(f"the units were trained on {len(data_ids)} different data sets: {data_ids}")
    runs = _runs(done, units)
    runs_every = _runs(done, every)
    prov = S.provenance_check(runs_every, args.allow_mixed)
    order = [v for v, _ in shown]
    summary = S.summarise(runs, order)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "study": args.study,
        "config": str(args.config),
        "config_sha256": base.sha256(),
        "seeds": shown_seeds,
        "episodes_per_task": args.episodes,
        "variants": order,
        "variants_left_out": [v for v, _ in S.STUDIES[args.study] if v not in {t for t, _ in table}],
        "tasks": base.data.tasks,
        "runs": runs,
        "summary": summary,
        "paired": S.paired(runs, order, shown_seeds),
        "provenance": prov,
        "skipped": {},
        "git_commit": S._git_commit(),
        "seconds": sum(r["seconds"] for r in recs.values()),
        "units": str(args.records),
        "data_content_sha256": data_ids[0],
        "precision": precisions[0],
        "machines": sorted({f"{r['machine']['cpu']} ({r['machine']['isa']})" for r in recs.values()}),
    }
    if stop:
        result["stopped_at_look"] = dict(stop)
    if apart:
        runs_apart = _runs(done, apart)
        order_apart = ["rgb-only", *stop["variants"]]
        result["stopped_at_look"].update(
            runs=runs_apart,
            summary=S.summarise(runs_apart, order_apart),
            paired=S.paired(runs_apart, order_apart, stop["seeds"]),
        )
    result["instruments"] = training_instruments(Path(args.records), every)
    if args.study == "hard" and all(
        k in result["paired"] for k in ("rgbd - rgb-only", "trikd - rgb-only", "trikd - joint")
    ):
        result["decision"] = S.decide(result["paired"])
    (out / "study.json").write_text(json.dumps(result, indent=2))
    md = S.markdown(result)
    if result["variants_left_out"]:
        md += (
            f"\nVariants: {', '.join(order)} of the study's table; left out (--variants): "
            f"{', '.join(result['variants_left_out'])}.\n"
        )
    if stop:
        md += stopped_markdown(result)
    md += instruments_markdown(result["instruments"])
    (out / "study.md").write_text(md)
    S.plot(result, out / "study.png")
    row = {
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "study": args.study,
        "command": " ".join(sys.argv),
        "config": str(args.config),
        "config_sha256": base.sha256(),
        "git_commit": result["git_commit"],
        "run_commits": prov["commits"],
        "mixed": prov["mixed"],
        "out": str(out),
        "units": str(args.records),
        "variants_left_out": result["variants_left_out"],
        **_log_stats(result),
        "runs": [
            {
                "variant": r["variant"],
                "seed": r["seed"],
                "commit": r["commit"],
                "clean": r["clean"],
                "checkpoint_sha256": r["checkpoint_sha256"],
                "artifact_sha256": r["artifact_sha256"],
            }
            for r in runs_every
        ],
    }
    if stop:
        row["stopped_at_look"] = {
            **{k: stop[k] for k in ("look", "variants", "seeds")},
            **(_log_stats(result["stopped_at_look"]) if apart else {}),
        }
    if "decision" in result:
        row["decision"] = result["decision"]
    with open(args.log, "a") as f:
        f.write(json.dumps(row) + "\n")
    print((out / "study.md").read_text())


# The distillation's training instruments (results/hard-explore.md: "whether trikd-frozen's L_SD
# stays bounded"), read from each record's metrics.csv, descriptive only: L_SD (the ``spatial``
# column) at the first row at or after INSTRUMENT_STEP (the main study's collapsed seeds had left
# the others there: 19-26 against 1.2-1.9), at its largest and at the last row, and the largest
# gradient norm. A unit without a ``spatial`` column (no distillation) has none.
INSTRUMENT_STEP = 1000


def training_instruments(records: Path, units: list[tuple[str, int]]) -> dict:
    out = {}
    for v, s in units:
        path = records / f"{v}-seed{s}" / "run__metrics.csv"
        if not path.exists():
            continue
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows or "spatial" not in rows[0]:
            continue
        steps = [int(r["step"]) for r in rows]
        l_sd = [float(r["spatial"]) for r in rows]
        grad = [float(r["grad_norm"]) for r in rows]
        at = next((i for i, x in enumerate(steps) if x >= INSTRUMENT_STEP), None)
        top = max(range(len(l_sd)), key=l_sd.__getitem__)
        out[f"{v}-seed{s}"] = {
            "l_sd_at": None if at is None else {"step": steps[at], "value": l_sd[at]},
            "l_sd_max": {"step": steps[top], "value": l_sd[top]},
            "l_sd_end": {"step": steps[-1], "value": l_sd[-1]},
            "grad_norm_max": max(grad),
        }
    return out


def instruments_markdown(inst: dict) -> str:
    if not inst:
        return ""
    lines = [
        "",
        "Training instruments (each record's metrics.csv; descriptive, not part of any decision): L_SD "
        f"(Eq. 2) at step {INSTRUMENT_STEP}, at its largest and at the end, and the largest gradient norm.",
        "",
        f"| unit | L_SD at {INSTRUMENT_STEP} | L_SD largest (step) | L_SD at the end (step) | largest gradient norm |",
        "| --- | --- | --- | --- | --- |",
    ]
    for unit, x in inst.items():
        at = "n/a" if x["l_sd_at"] is None else f"{x['l_sd_at']['value']:.3g}"
        lines.append(
            f"| {unit} | {at} | {x['l_sd_max']['value']:.3g} ({x['l_sd_max']['step']:,}) | "
            f"{x['l_sd_end']['value']:.3g} ({x['l_sd_end']['step']:,}) | {x['grad_norm_max']:.3g} |"
        )
    return "\n".join(lines) + "\n"


# The exploratory arms' one look (results/hard-explore.md, "One look"), written on 2026-12-25
# before any outcome of its units was read: once seeds 6-8 are recorded, an arm whose mean
# paired difference over them is LOOK_STOP_AT_OR_BELOW or less stops. Arms by study: name, the
# paired comparison that decides it.
LOOK_ARMS = {"frozen-teacher": [("arm 1", "rgbd - rgb-only"), ("arm 3", "trikd-frozen - rgb-only")]}
LOOK_STOP_AT_OR_BELOW = 0.0


def look_decision(study: str, paired: dict) -> dict:
    """The look's rule on ``paired`` (:func:`S.paired` of the look's seeds): each arm stops or
    runs on; what runs next (``variants_next``: the units later sessions take, ``--variants``)
    and what that means, as the plan words it."""
    arms = {}
    for name, key in LOOK_ARMS[study]:
        if key not in paired:
            raise UnitError(f"the look needs {key!r}; this table pairs only {sorted(paired)}")
        mean = paired[key]["mean"]
        # rounded: a mean that is exactly 0 in success counts must not run on by float noise
        arms[name] = {"pair": key, "mean": mean, "stops": bool(round(mean, 9) <= LOOK_STOP_AT_OR_BELOW)}
    a1, a3 = arms["arm 1"]["stops"], arms["arm 3"]["stops"]
    every = [v for v, _ in S.STUDIES[study]]
    if a1 and a3:
        variants = []
        next_ = (
            "both arms stop: no further unit of frozen-teacher starts, and arm 2 starts "
            "(scripts/hard-explore-128-session.sh); both are reported on the look's seeds, stopped"
        )
    elif a3:
        variants = ["rgb-only", "rgbd"]
        next_ = (
            "arm 3 stops: its trikd-frozen units stop, reported on the look's seeds; rgb-only and rgbd "
            "run on to the last seed (--variants rgb-only,rgbd)"
        )
    elif a1:
        variants = every
        next_ = (
            "arm 1 stops while arm 3 runs on: every unit runs on, the rgbd units as arm 3's teachers; "
            "arm 1 is still reported on every seed, and cannot win"
        )
    else:
        variants, next_ = every, "neither arm stops: every unit runs on to the last seed"
    return {"arms": arms, "variants_next": variants, "next": next_}


def _points(x: float) -> str:
    return f"{round(100 * x, 1) + 0.0:+.1f}"  # + 0.0: no "-0.0"


def look_seeds_of(args, seeds: list[int]) -> list[int]:
    """``--look-seeds``, checked: a proper subset of the protocol's seeds, for a study with a
    planned look."""
    if args.study not in LOOK_ARMS:
        raise UnitError(f"no look is planned for study {args.study!r} (planned: {sorted(LOOK_ARMS)})")
    look = [int(x) for x in args.look_seeds.split(",") if x.strip()]
    if not look or sorted(set(look)) != sorted(look) or not set(look) < set(seeds):
        raise UnitError(f"--look-seeds {args.look_seeds!r}: not a proper subset of the protocol's seeds {seeds}")
    return look


def look_taken(out: Path, look: list[int]) -> dict | None:
    """OUT/look.json if the one look was taken, else None; refused if it was taken at other seeds."""
    prev = out / "look.json"
    if not prev.exists():
        return None
    res = json.loads(prev.read_text())
    if res["look_seeds"] != look:
        raise UnitError(f"{prev}: the one look was taken at seeds {res['look_seeds']}")
    return res


def take_look(study: str, table, seeds: list[int], look: list[int], done: dict, out: Path) -> str:
    """The look itself: the paired comparisons over ``look``, the rule on them, OUT/look.json
    and OUT/look.md written; returns look.md's text."""
    missing = [f"{v}-seed{s}" for s in look for v, _ in table if (v, s) not in done]
    if missing:
        raise UnitError(f"the look waits for {len(missing)} unit(s): {missing}")
    order = [v for v, _ in table]
    runs = [done[(v, s)] for v, _ in table for s in look]
    paired = S.paired(runs, order, look)
    rule = look_decision(study, paired)
    res = {
        "study": study,
        "seeds": seeds,
        "look_seeds": look,
        "stop_at_or_below": LOOK_STOP_AT_OR_BELOW,
        "paired": {k: {"per_seed": x["per_seed"], "mean": x["mean"], "t95": x["t95"]} for k, x in paired.items()},
        **rule,
        "git_commit": S._git_commit(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    lines = [
        f"# {study}: the look at seeds {', '.join(map(str, look))} of {', '.join(map(str, seeds))}",
        "",
        f"An arm stops if its mean paired difference is {100 * LOOK_STOP_AT_OR_BELOW:g} points or less. "
        "Nothing is claimed from a look.",
        "",
        "| arm | paired | per seed (points) | mean | t 95% | |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, a in rule["arms"].items():
        x = paired[a["pair"]]
        per = ", ".join(_points(d) for d in x["per_seed"])
        lines.append(
            f"| {name} | {a['pair']} | {per} | {_points(x['mean'])} | {_points(x['t95'][0])} to "
            f"{_points(x['t95'][1])} | {'stops' if a['stops'] else 'runs on'} |"
        )
    lines += ["", f"Next: {rule['next']}.", ""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "look.md").write_text("\n".join(lines))
    (out / "look.json").write_text(json.dumps(res, indent=2) + "\n")  # last: look.json marks the look taken
    return "\n".join(lines)


def cmd_look(args) -> None:
    """The one look a plan allows before the end (LOOK_ARMS): the paired comparisons over the
    seeds it names, once each of their units is recorded, and the plan's futility rule on them.
    It reads outcomes, so it refuses while any unit of those seeds is missing; it is written once
    (OUT/look.json): a look at other seeds is refused."""
    table, seeds, base, _common, protocol = setup(args)
    look = look_seeds_of(args, seeds)
    out = Path(args.out)
    prev = look_taken(out, look)
    if prev is not None:  # the one look stands as taken (its time too): read back, never redone
        print(f"== look: taken at {prev['time']} ({out / 'look.json'}); not taken again", flush=True)
        print((out / "look.md").read_text())
        return
    print(take_look(args.study, table, seeds, look, load_records(Path(args.records), protocol), out))


def cmd_machine(args) -> None:
    """Name the machine in a record written before records named it: this host's facts, noted
    afterwards, with the evidence that the unit trained on this host."""
    _table, _seeds, base, _common, protocol = setup(args)
    p = Path(args.records) / args.unit / "record.json"
    if not p.exists():
        raise UnitError(f"{p}: no such record")
    r = json.loads(p.read_text())
    if r.get("protocol") != protocol:
        raise UnitError(f"{p}: recorded under another protocol")
    if "machine" in r:
        raise UnitError(f"{p}: already names its machine")
    r["machine"] = {**machine_facts(base), "noted": time.strftime("%Y-%m-%dT%H:%M:%S"), "evidence": args.evidence}
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(r, indent=1) + "\n")
    tmp.rename(p)
    print(f"{p}: machine {r['machine']['cpu']}, precision {r['machine']['precision']} (noted afterwards)")


def cmd_carry(args) -> None:
    """Carry a unit by hand: its build was stopped (after a checkpoint) because it would not end
    before the session does; its run directory goes to the carry as carry-over would put it."""
    _table, _seeds, base, _common, protocol = setup(args)
    v, sep, seed = args.unit.rpartition("-seed")
    if not sep or not seed.isdigit() or v not in {u for u, _ in S.STUDIES[args.study]}:
        raise UnitError(f"--unit {args.unit!r} is not VARIANT-seedK of the {args.study} study")
    if int(seed) not in [int(x) for x in args.seeds.split(",")]:
        raise UnitError(f"--unit {args.unit!r}: seed {seed} is not one of the study's seeds")
    if (Path(args.records) / args.unit / "record.json").exists():
        raise UnitError(f"{args.unit} is recorded: nothing to carry")
    d = Path(args.out) / args.unit
    meta = save_carry(Path(args.carry), v, int(seed), d, base, protocol, args.seconds, machine_facts(base))
    if meta is None:
        raise UnitError(f"{d / 'run/last.pt'}: no checkpoint, nothing to carry")
    print(f"== carry: {v} seed {seed} at step {meta['step']}/{meta['steps']} kept in {Path(args.carry) / args.unit}")


def cmd_status(args) -> None:
    """Where the study stands, unit by unit, and the unit-hours left: which units are recorded
    (when, over how many sessions, how long), which are carried and at which step, which are
    still to do. No outcome is read or printed: nothing of the study's result is seen before
    every unit is recorded."""
    table, seeds, base, _common, protocol = setup(args)
    done = load_records(Path(args.records), protocol)
    carried = load_carry(Path(args.carry), protocol) if args.carry else {}
    expect = parse_expect(args.expect)
    steps = base.train.steps
    stopped, look_seeds = set(), []
    taken = Path(args.look_out) / "look.json" if args.look_out else None
    if taken and taken.exists():  # the look's rule, not its outcomes: what no longer starts
        res = json.loads(taken.read_text())
        stopped, look_seeds = {v for v, _ in table} - set(res["variants_next"]), res["look_seeds"]
    rows, left_min = [], 0.0
    for s in seeds:
        for v, _ in table:
            if (v, s) in done:
                r = done[v, s]
                n = len(r.get("sessions") or []) or 1
                state, left = f"recorded {r['finished'][:16]}: {r['seconds'] / 60:.0f} min over {n} session(s)", 0.0
            elif v in stopped and s not in look_seeds:
                state, left = f"stopped by the look ({taken.parent / 'look.md'})", 0.0
            elif args.out and (Path(args.out) / f"{v}-seed{s}/run/last.pt").exists():
                step = checkpoint_step(Path(args.out) / f"{v}-seed{s}/run/last.pt")
                state = f"in progress here at step {step}/{steps}"
                left = unit_minutes(v, Path(args.out) / f"{v}-seed{s}", steps, done, expect)
            elif (v, s) in carried:
                m = carried[v, s]
                state = f"carried at step {m['step']}/{m['steps']} ({len(m['sessions'])} session(s))"
                left = minutes_left(v, m["step"], steps, done, expect)
            else:
                state, left = "to do", expected_minutes(v, done, expect)
            left_min += left
            rows.append(f"| {v} | {s} | {state} | {left:.0f} |")
    print(f"# {args.study} study: {len(done)}/{len(seeds) * len(table)} units recorded, {len(carried)} carried")
    print()
    print("| variant | seed | state | minutes left (estimate) |")
    print("| --- | --- | --- | --- |")
    print("\n".join(rows))
    print()
    print(
        f"≈ {left_min / 60:.1f} unit-hours left: each variant's slowest recorded unit + 10% (its sessions' wall "
        "time, pauses included), else --expect or a built-in guess; several lanes share these hours"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("run", "table", "machine", "carry", "status", "look"):
        s = sub.add_parser(name)
        s.add_argument("--study", default="hard")
        s.add_argument("--config", required=True)
        s.add_argument("--seeds", required=True)
        s.add_argument("--episodes", type=int, required=True)
        s.add_argument("--set", action="append", default=[])
        s.add_argument("--records", required=True, help="directory of unit records (committed)")
        s.add_argument(
            "--variants",
            help="a subset of the study's variants, comma-separated (default: all): the units this "
            "command takes; the protocol, and so the records, still name the whole table",
        )
    r = sub.choices["run"]
    r.add_argument("--out", required=True, help="the study's working directory (checkpoints, artifacts)")
    r.add_argument(
        "--deadline",
        help="start no unit expected to end after this time (ISO 8601: local time, or with an offset such as Z)",
    )
    r.add_argument(
        "--expect",
        action="append",
        default=[],
        metavar="VARIANT=MINUTES",
        help="expected minutes of a unit of VARIANT (default: 1.1x its slowest recorded unit, which "
        "counts any pause of the machine, else a built-in guess)",
    )
    r.add_argument(
        "--carry",
        help="directory (committed) for the unit in progress when none fits: its build runs "
        "until the deadline and the next session resumes it",
    )
    r.add_argument(
        "--lanes",
        type=int,
        default=1,
        help="units trained side by side, each on cores/LANES threads (benches/parallel_training.py: "
        "2 lanes train 1.10x the steps/s of one unit on both cores here)",
    )
    r.add_argument(
        "--preload",
        help="a malloc library for every unit's processes (LD_PRELOAD), e.g. "
        "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4 (results/parallel-training.md: +4-7%% here)",
    )
    r.add_argument(
        "--snapshot-every",
        type=float,
        default=45.0,
        metavar="MIN",
        help="with --carry: a build's run directory goes to the carry this often, after a fresh checkpoint, "
        "while it trains on (the session's committer keeps it), so a session cut off mid-build loses at most "
        "this much of it; 0: only at the deadline (default: 45; each snapshot commits a checkpoint, ≈ 10 MB of .git)",
    )
    r.add_argument(
        "--look-seeds",
        help="the plan's one look (as the look subcommand), taken as soon as every unit of these seeds is "
        "recorded; afterwards only the variants its rule lets run on start (look.json's variants_next)",
    )
    r.add_argument("--look-out", help="with --look-seeds: where look.json and look.md go (read if there)")
    r.add_argument("--poll", type=float, default=5.0, help=argparse.SUPPRESS)
    r.add_argument("--compiler", help=argparse.SUPPRESS)  # tests: a stand-in for monolift-compile
    m = sub.choices["machine"]
    m.add_argument("--unit", required=True, help="VARIANT-seedK, a record without its machine")
    m.add_argument("--evidence", required=True, help="why this host is the one the unit trained on")
    c = sub.choices["carry"]
    c.add_argument("--unit", required=True, help="VARIANT-seedK, whose build was stopped after a checkpoint")
    c.add_argument("--out", required=True, help="the study's working directory")
    c.add_argument("--carry", required=True)
    c.add_argument("--seconds", type=int, required=True, help="how long this session built the unit")
    st = sub.choices["status"]
    st.add_argument("--carry", help="the carry directory (units in progress)")
    st.add_argument("--out", help="the study's working directory: units in progress on this machine")
    st.add_argument("--expect", action="append", default=[], metavar="VARIANT=MINUTES")
    st.add_argument("--look-out", help="where the plan's look went (run --look-out): units it stopped are not left")
    t = sub.choices["table"]
    t.add_argument("--out", required=True)
    t.add_argument("--log", required=True, help="results/log.jsonl to append the study's row to")
    t.add_argument("--allow-mixed", action="store_true")
    t.add_argument(
        "--look-out",
        help="where the plan's look went (run --look-out): a variant it stopped is reported on the look's "
        "seeds, in a section of its own, and the table covers the others on every seed",
    )
    lk = sub.choices["look"]
    lk.add_argument("--look-seeds", required=True, help="the seeds the plan's one look reads, e.g. 6,7,8")
    lk.add_argument("--out", required=True, help="where look.json and look.md go")
    args = ap.parse_args(argv)
    global RUN_ID
    RUN_ID = f"{platform.node()}:{os.getpid()}:{time.time_ns()}"
    try:
        no_bf16_environment()
        {
            "run": cmd_run,
            "table": cmd_table,
            "machine": cmd_machine,
            "carry": cmd_carry,
            "status": cmd_status,
            "look": cmd_look,
        }[args.cmd](args)
    except (UnitError, S.StudyError) as e:
        print(f"study_units: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
