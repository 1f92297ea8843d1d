#!/usr/bin/env bash
# One working session of the pre-registered hard-task study (issue 16; results/hard-study.md):
# scripts/study-session.sh with its name, its frozen commit and its protocol. Records in
# results/hard-study-runs/, the unit in progress in results/hard-study-carry/.
#
#   bash scripts/hard-study-session.sh 2026-12-18T05:20 [--expect rgb-only=55 ...] [>> logs/hard-study.log]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 1 ] || { echo "usage: $0 DEADLINE [--expect VARIANT=MINUTES ...] (ISO 8601 local time: no unit starts that would end after it)" >&2; exit 2; }
deadline="$1"
shift
commit=de9c492  # results/hard-study.md: the pre-registration
exec bash "$root/scripts/study-session.sh" hard-study "$commit" "$deadline" \
  --config models/hard.toml --seeds 0,1,2,3,4,5 --episodes 30 "$@"
