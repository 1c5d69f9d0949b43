#!/usr/bin/env bash
# The paper's experiments on the default benchmark dataset, end to end (what docs/results.md reports).
#
#   bash bench/experiments.sh [DIR]                 # default DIR=out/bench; ~2 h for `planning` on 2 cores
#   SCENES=200 VAL_SCENES=40 PRESET=base JOBS=1 bash bench/experiments.sh out/bench-gpu   # bigger: a flag away
#   EXPERIMENTS="planning long-tail" bash bench/experiments.sh               # a subset
#   SEEDS=1 EXPERIMENTS="new-city prompt-fields" bash bench/experiments.sh   # fewer seeds for the rest
#   SCENES=4 VAL_SCENES= EXTRA=--quick bash bench/experiments.sh out/smoke  # a smoke run of the whole sequence
#
# The default benchmark dataset: `synth --scenes 44 --val-scenes 16 --seed 0` (both cities alternating,
# 400x225 camera JPEGs): 1,760 keyframes, 28 train scenes (1,120 samples) and 16 val scenes (640 samples),
# so the tables' scene-clustered intervals resample 16 scenes; training costs what the former 36-scene
# default (8 val scenes) did. With the `small` preset (8 epochs, batch 4) one run is 2,240 optimizer steps.
# Every step is resumable: rerun the same command and finished stages and runs are skipped. Each finished
# run's evaluation outputs are committed to docs/results/runs/ (EXTRA="--results DIR" for another folder):
# `git add docs/results/runs` keeps them, and the same command on a fresh clone skips them; add
# EXTRA=--plan to size what is left, EXTRA=--tables-only to recompute the tables from the results alone.
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${1:-out/bench}
SCENES=${SCENES:-44}
VAL_SCENES=${VAL_SCENES-16}  # of SCENES; set empty (VAL_SCENES=) for 20 % of each city's scenes
SEEDS=${SEEDS:-3}
JOBS=${JOBS:-2}
PRESET=${PRESET:-small}
LM=${LM:-minilm}
EXPERIMENTS=${EXPERIMENTS:-planning long-tail lm new-city prompt-fields}
EXTRA=${EXTRA:-}  # more `experiment` options, e.g. --quick or "--set train.lr=1e-4"
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python

D=$DIR/dataroot W=$DIR/work
if [ ! -f "$D/v1.0-synth/scene.json" ]; then
  "$PY" cli.py synth --out "$D" --scenes "$SCENES" --seed 0 ${VAL_SCENES:+--val-scenes "$VAL_SCENES"}
fi
"$PY" cli.py build-tables --dataroot "$D" --work "$W"
"$PY" cli.py build-prompts --dataroot "$D" --work "$W" --variants full,no-label,no-bbox,no-traj,no-command
# The committed runs under docs/results/runs/ trained on minilm computed in fp32 (docs/results.md, Setup): the run
# key names the LM, not its vectors, so a WORK embedded otherwise would be compared with them as if it were the
# same. Runs trained since 2026-12-25 record their cache (embeddings.json) and the runner refuses a mismatch.
# EMBED_DTYPE=bf16 embeds faster on a CPU with bf16 (AMX / AVX512-BF16); then add EXTRA="--results DIR".
DTYPE=${EMBED_DTYPE:-fp32}
[ -f "$W/embeddings/$LM/manifest.json" ] || "$PY" cli.py embed --work "$W" --lm "$LM" --dtype "$DTYPE"
for name in $EXPERIMENTS; do
  echo "== experiment $name ($(date -u +%H:%M:%S))"
  "$PY" cli.py experiment "$name" --dataroot "$D" --work "$W" --out "$DIR/exp" --lm "$LM" \
    --seeds "$SEEDS" --preset "$PRESET" --jobs "$JOBS" $EXTRA
done
echo "results: $DIR/exp/<experiment>/results.md"
