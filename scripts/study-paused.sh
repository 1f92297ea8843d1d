#!/usr/bin/env bash
# Run a command with the study paused (the hard study or its exploratory arms): every process
# group under the running scripts/study-session.sh (its own, and those of the carry-over
# builds, which start in their own sessions) gets SIGSTOP first and SIGCONT when the command ends, whatever way it
# ends. Each pause is logged to logs/pause.log (the study's records count pauses in their wall
# time, so the log says where they went). With no study running it just runs the command.
# Pauses may overlap: each holds a file in logs/study-pauses.d/ (beside the log) while its
# command runs, and the study continues only when the last live one ends.
#
#   bash scripts/study-paused.sh "why" -- COMMAND [ARGS...]
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 3 ] && [ "$2" = "--" ] || { echo "usage: $0 WHY -- COMMAND [ARGS...]" >&2; exit 2; }
why="$1"
shift 2
log="${STUDY_PAUSED_LOG:-$root/logs/pause.log}"
mkdir -p "$(dirname "$log")"
top=$(pgrep -f "${STUDY_PAUSED_MATCH:-scripts/study-session.sh}" | head -1)  # (tests match another)
groups=()
if [ -n "$top" ]; then
  # every descendant of the session script, and the process groups they are in
  pids=("$top")
  frontier=("$top")
  while [ ${#frontier[@]} -gt 0 ]; do
    next=()
    for p in "${frontier[@]}"; do
      while read -r c; do [ -n "$c" ] && next+=("$c"); done < <(pgrep -P "$p")
    done
    pids+=("${next[@]}")
    frontier=("${next[@]}")
  done
  mapfile -t groups < <(for p in "${pids[@]}"; do ps -o pgid= -p "$p" 2>/dev/null; done | tr -d ' ' | sort -u)
fi
holds="$(dirname "$log")/study-pauses.d"
if [ ${#groups[@]} -gt 0 ]; then
  mkdir -p "$holds"
  echo "$why" > "$holds/$$"
  resume() {
    rm -f "$holds/$$"
    local other others=()
    for other in "$holds"/*; do
      [ -e "$other" ] || continue
      if kill -0 "${other##*/}" 2>/dev/null; then others+=("${other##*/}"); else rm -f "$other"; fi
    done
    if [ ${#others[@]} -gt 0 ]; then
      echo "ended $(date -u +%H:%M:%S); still paused for pid ${others[*]} ($(cat "$holds/${others[0]}" 2>/dev/null))" >> "$log"
      return
    fi
    for g in "${groups[@]}"; do kill -CONT -- "-$g" 2>/dev/null; done
    echo "resumed $(date -u +%H:%M:%S) (groups ${groups[*]})" >> "$log"
  }
  trap resume EXIT
  trap 'exit 130' INT TERM
  echo "paused $(date -u +%H:%M:%S) for $why (groups ${groups[*]})" >> "$log"
  for g in "${groups[@]}"; do kill -STOP -- "-$g"; done
fi
"$@"
