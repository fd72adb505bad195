#!/usr/bin/env bash
# Run the training jobs of results/sweep_jobs.txt, JOBS at a time, into results/runs/<algo>_n<N>_s<seed>/.
# A job whose run directory already holds policy.pt is skipped; a killed one resumes from its checkpoint.
# Usage: results/sweep.sh [jobs file] (env: JOBS=2, PYTHON=.venv/bin/python)
set -euo pipefail
cd "$(dirname "$0")/.."
JOBS_FILE=${1:-results/sweep_jobs.txt}
PY=${PYTHON:-.venv/bin/python}
export OMP_NUM_THREADS=1
grep -v '^\s*#' "$JOBS_FILE" | grep -v '^\s*$' | while read -r algo n seed frames; do
  echo "$algo $n $seed $frames"
done | xargs -P "${JOBS:-2}" -L 1 bash -c '
  algo=$0; n=$1; seed=$2; frames=$3; dir=results/runs/${algo}_n${n}_s${seed}
  if [ -f "$dir/policy.pt" ]; then echo "skip $dir"; exit 0; fi
  resume=(); [ -f "$dir/checkpoint.pt" ] && resume=(resume="$dir")
  mkdir -p "$dir"
  echo "start $dir"
  '"$PY"' -m connav_rl.train algo="$algo" n_robots="$n" seed="$seed" total_frames="$frames" \
      logger=csv threads=1 progress=false checkpoint_every=10 hydra.run.dir="$dir" "${resume[@]}" \
      > "$dir/train.log" 2>&1 && echo "done $dir" || echo "FAILED $dir"
'
