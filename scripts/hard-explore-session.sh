#!/usr/bin/env bash
# One working session of the hard study's exploratory arms (issue 16 item 8;
# results/hard-explore.md): scripts/study-session.sh with their name, their frozen commit and
# their protocol — study frozen-teacher on range heatmaps, seeds 6-11, in data files of their
# own. Records in results/hard-explore-runs/, the unit in progress in results/hard-explore-carry/.
# The plan's one look is taken as soon as seeds 6-8 are recorded (results/hard-explore-look/),
# and from then on only the variants its rule lets run on start; once it has stopped both arms,
# or once every unit it let run on is recorded, arm 2's session (scripts/hard-explore-128-session.sh)
# follows with the same deadline and options, unless one of arm 2's sessions runs already (its
# lanes may be started beside arm 1's last units: the plan orders the arms only to spend the machine).
#
#   MONOLIFT_NO_BF16=1 bash scripts/hard-explore-session.sh 2026-12-25T02:10 --lanes 2 [--expect rgbd=270 ...] [>> logs/hard-explore.log]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 1 ] || { echo "usage: $0 DEADLINE [study_units.py run options...] (ISO 8601 local time: no unit starts that would end after it)" >&2; exit 2; }
deadline="$1"
shift
commit=2f09240  # results/hard-explore.md: the plan
seeds=6,7,8,9,10,11
bash "$root/scripts/study-session.sh" hard-explore "$commit" "$deadline" \
  --study frozen-teacher --config models/hard.toml --seeds "$seeds" --episodes 30 \
  --set 'data.heatmap_range=[1.1,2.5]' --set data.path=data/hard-explore.hdf5 \
  --set data.heldout_path=data/hard-explore-heldout.hdf5 \
  --look-seeds 6,7,8 --look-out "$root/results/hard-explore-look" "$@"
# Arm 2 comes after arms 1 and 3 (the plan, "Arm 2"): it starts, in what is left of this session,
# once the look has stopped both arms, or once every unit the look let run on is recorded.
look="$root/results/hard-explore-look/look.json"
if [ -f "$look" ] && why="$(python3 - "$look" "$root/results/hard-explore-runs" "$seeds" <<'PY'
import json, pathlib, sys
look, records, seeds = json.load(open(sys.argv[1])), pathlib.Path(sys.argv[2]), sys.argv[3].split(",")
on = look["variants_next"]
if not on:
    print("the look stopped arms 1 and 3")
    sys.exit(0)
left = [f"{v}-seed{s}" for v in on for s in seeds if not (records / f"{v}-seed{s}" / "record.json").exists()]
if left:
    sys.exit(1)
print(f"every unit the look let run on ({', '.join(on)}, seeds {', '.join(seeds)}) is recorded")
PY
)"; then
  held="$root/results/.hard-explore-128-runs.run.lock"  # study_units.py's sole_run: arm 2 runs already
  if [ -f "$held" ] && ! flock -n "$held" true; then
    echo "hard-explore-session: $why ($look); arm 2 runs already ($(cat "$held")): not started again"
    exit 0
  fi
  echo "hard-explore-session: $why ($look); arm 2 starts: scripts/hard-explore-128-session.sh"
  exec bash "$root/scripts/hard-explore-128-session.sh" "$deadline" "$@"
fi
