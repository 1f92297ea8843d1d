#!/usr/bin/env bash
# One working session of the hard study's exploratory arm 2 (issue 16 item 8;
# results/hard-explore.md, "Arm 2"): scripts/study-session.sh with its name, its frozen commit and
# its protocol — RGB-only and RGB+Depth of study frozen-teacher at 128x128 on range heatmaps,
# seeds 18-23, in data files of their own (collected at 128x128 by the first session). The
# trainer, compiler and evaluator are those of arms 1 and 3 (2f09240). Records in
# results/hard-explore-128-runs/, the unit in progress in results/hard-explore-128-carry/.
#
#   MONOLIFT_NO_BF16=1 bash scripts/hard-explore-128-session.sh 2026-12-26T02:10 --lanes 2 [--expect rgbd=480 ...] [>> logs/hard-explore-128.log]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 1 ] || { echo "usage: $0 DEADLINE [study_units.py run options...] (ISO 8601 local time: no unit starts that would end after it)" >&2; exit 2; }
deadline="$1"
shift
commit=2f09240  # arms 1 and 3's trainer; arm 2's plan: results/hard-explore.md
exec bash "$root/scripts/study-session.sh" hard-explore-128 "$commit" "$deadline" \
  --study frozen-teacher --variants rgb-only,rgbd --config models/hard.toml --seeds 18,19,20,21,22,23 \
  --episodes 30 --set model.image_size=128 --set 'data.heatmap_range=[1.1,2.5]' \
  --set data.path=data/hard-explore-128.hdf5 --set data.heldout_path=data/hard-explore-128-heldout.hdf5 "$@"
