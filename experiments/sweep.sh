#!/usr/bin/env bash
# Run the training jobs of a jobs file, JOBS at a time, into $RUNS_DIR/<algo>_n<N>_s<seed>/.
# A jobs line is: algo n_robots seed total_frames [more overrides, e.g. expert=scripted].
# A job whose run directory already holds policy.pt is skipped; a killed one resumes from its checkpoint.
# So is a finished one whose weights are not here (a fresh checkout: git keeps a run's metrics, not its
# .pt files): its metrics.jsonl reached total_frames; delete the directory to train it again.
# Usage: experiments/sweep.sh [jobs file] (env: JOBS=2, PYTHON=.venv/bin/python, RUNS_DIR=results/runs)
set -euo pipefail
cd "$(dirname "$0")/.."
JOBS_FILE=${1:-experiments/sweep_jobs.txt}
PY=${PYTHON:-.venv/bin/python}
export RUNS_DIR=${RUNS_DIR:-results/runs}
export OMP_NUM_THREADS=1
grep -v '^\s*#' "$JOBS_FILE" | grep -v '^\s*$' | xargs -P "${JOBS:-2}" -L 1 bash -c '
  algo=$0; n=$1; seed=$2; frames=$3; shift 3; dir=$RUNS_DIR/${algo}_n${n}_s${seed}
  if [ -f "$dir/policy.pt" ]; then echo "skip $dir"; exit 0; fi
  if [ ! -f "$dir/checkpoint.pt" ] && [ -s "$dir/metrics.jsonl" ] && '"$PY"' -c "import json, sys; \
      sys.exit(json.loads(open(sys.argv[1]).read().splitlines()[-1])[\"frames\"] < int(sys.argv[2]))" \
      "$dir/metrics.jsonl" "$frames"; then echo "skip $dir (finished; its weights are not here)"; exit 0; fi
  resume=(); [ -f "$dir/checkpoint.pt" ] && resume=(resume="$dir")
  mkdir -p "$dir"
  echo "start $dir"
  '"$PY"' -m connav_rl.train algo="$algo" n_robots="$n" seed="$seed" total_frames="$frames" "$@" \
      logger=csv threads=1 progress=false checkpoint_every=10 hydra.run.dir="$dir" "${resume[@]}" \
      > "$dir/train.log" 2>&1 && echo "done $dir" || echo "FAILED $dir"
'
