#!/usr/bin/env bash
# Joins the shards of an eval run: merge.sh RESULTS N  ->  RESULTS/eval.json and RESULTS/eval.md.
# Refuses to merge while a shard is missing (a failed or unfinished task), naming it.
set -euo pipefail
RESULTS="${1:?usage: merge.sh RESULTS N}"
N="${2:?usage: merge.sh RESULTS N}"
files=()
for ((i = 0; i < N; i++)); do
    f="$RESULTS/shard_$i.json"
    [[ -f "$f" ]] || { echo "error: $f missing: shard $i/$N has not finished (rerun that task)" >&2; exit 1; }
    files+=("$f")
done
exec "${UNIWORLD:-uniworld}" eval merge "${files[@]}" --json "$RESULTS/eval.json" --markdown "$RESULTS/eval.md"
