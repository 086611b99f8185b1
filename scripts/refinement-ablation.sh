#!/usr/bin/env bash
# The refinement levers beyond the cpu preset's default, each alone on top of it, on reach-v3 and push-v3
# (docs/results/refinement/README.md has the rows before them): train 3600 iterations on the first 400 train
# episodes (the same budget as every row), export, rank on the 100 validation episodes with `r2diff
# denoise-check`, and report on the 100 test starts with `r2diff eval` (C++ engine in Meta-World).
# Each step is skipped when its output exists and training resumes from its checkpoint, so the script
# continues where it was stopped. A finished row is added to RESULTS/manifest.json and the table and chart
# (r2diff ablation) are rewritten. Two recipes run at once (JOBS), one torch thread each.
#
# Usage: bash scripts/refinement-ablation.sh [DATA_DIR [RUN_DIR]]
#   DATA_DIR holds TASK.h5 (r2diff collect --task TASK --out DATA_DIR/TASK.h5 --train 500 --test 100),
#   default data; RUN_DIR default runs/ablation. Results: docs/results/refinement/TASK-RECIPE-{check,eval}.json.
set -euo pipefail

DATA_DIR=${1:-data}
RUN_DIR=${2:-runs/ablation}
RESULTS=${RESULTS:-docs/results/refinement}
JOBS=${JOBS:-2}
TASKS=${TASKS:-"reach-v3 push-v3"}
ITERATIONS=${ITERATIONS:-3600}  # the rows' budget; smaller only to try the script
EPISODES=${EPISODES:-100}      # validation episodes and test starts
ONLY=${ONLY:-}                 # recipe names to run (space separated); default: all of them
export MUJOCO_GL=${MUJOCO_GL:-egl}

# recipe name -> the flags it adds to the cpu default (centred images, 24 DCT terms, epsilon, L1, equal weights),
# in the order they run
RECIPES=(
  "default"  # the cpu default itself: the reference row of a new dataset
  "conv5 --motion-conv 5"
  "sample --prediction-type sample"
  "seed1 --seed 1"  # the default again from other initial weights, batch order and noise: the rows' noise floor
  "spectrum --noise-spectrum neighbours"  # noise per DCT term as the neighbour differences spread over the terms
  "spectrum30 --noise-spectrum neighbours --spectrum-floor 0.3"  # the same, every term keeping >= 30 % of the noise
  "basis12 --motion-basis 12"  # half the DCT terms: the fast terms, where refinement leaves its roughness, are gone
  "bspline24 --motion-basis-kind bspline"  # 24 cubic B-splines for the 24 DCT terms: the same size, no ringing
  "bspline12 --motion-basis 12 --motion-basis-kind bspline"
  "mid --preset mid"  # d 64 x 4 layers (the later --preset wins), 2x the cost per iteration
  "v --prediction-type v_prediction"
  "snr5 --snr-gamma 5"
  "l2 --loss l2"
  # Rows of @BASE take BASE's trained run and pass their flags to r2diff export instead (no training of their own):
  # keep the first K DCT terms of each refinement's correction to the retrieved motion. Run after BASE's row.
  "correct4 @default --correction-terms 4"
  "correct6 @default --correction-terms 6"
)

row() {
  local task=$1 name=$2
  shift 2
  local base=$name train_flags=("$@") export_flags=()
  if [[ ${1:-} == @* ]]; then
    base=${1#@}
    shift
    export_flags=("$@")
    train_flags=()
    local recipe
    while IFS= read -r recipe; do
      if [[ ${recipe%% *} == "$base" && $recipe == *" "* ]]; then read -r -a train_flags <<< "${recipe#* }"; fi
    done <<< "$RECIPES_TEXT"
  fi
  local run="$RUN_DIR/$task-$base" model="$RUN_DIR/models/$task-$name.safetensors" data="$DATA_DIR/$task.h5"
  local check="$RESULTS/$task-$name-check.json" eval="$RESULTS/$task-$name-eval.json"
  mkdir -p "$RUN_DIR/models" "$RESULTS"
  # Each command once: what runs is what the manifest records (the progress and resume flags aside).
  local train_cmd=(r2diff train --data "$data" --preset cpu --schedule tuned --lower-beta0 --lr 1e-3 --lr-schedule cosine
    --iterations "$ITERATIONS" --threads 1 --limit-episodes 400 --val-episodes 100 --checkpoint-every 100 --out "$run"
    ${train_flags[@]+"${train_flags[@]}"})
  local export_cmd=(r2diff export "$run" --data "$data" --out "$model" ${export_flags[@]+"${export_flags[@]}"})
  local check_cmd=(r2diff denoise-check --model "$model" --data "$data" --episodes "$EPISODES" --out "$check")
  local eval_cmd=(r2diff eval --model "$model" --data "$data" --methods r2diff-ret,ste,mse,cheat,cheat-refine
    --episodes "$EPISODES" --threads 1 --out "$eval")
  if [[ ! -f $model ]]; then
    local resume=()
    [[ -f $run/checkpoint.pt ]] && resume=(--resume)
    # Each step returns on failure: row runs where errexit is ignored (xargs' bash -c, under ||), and a training
    # stopped half way must not be exported as if it had finished.
    "${train_cmd[@]}" --no-progress "${resume[@]}" || return
    "${export_cmd[@]}" || return
  fi
  [[ -f $check ]] || "${check_cmd[@]}" || return
  [[ -f $eval ]] || "${eval_cmd[@]}" --no-progress || return
  # The row goes into the manifest (one writer at a time) and the table is rewritten.
  local commands
  commands=$(printf '%s\n' "# bash scripts/refinement-ablation.sh runs these four:" "${train_cmd[*]}" "${export_cmd[*]}" \
    "${check_cmd[*]}" "${eval_cmd[*]}")
  # A row on a schema-2 dataset (motions follow the mocap) is read only against rows on the same data.
  local flags="${train_flags[*]-}${export_flags[*]:+ exported with ${export_flags[*]}}"
  local schema marked_recipe="basis 24 + centred (the cpu default)${flags:+ ${flags# }}" short=$name
  schema=$(python -c 'import sys, h5py; print(int(h5py.File(sys.argv[1], "r").attrs["schema_version"]))' "$data") || return
  if [[ $schema != 1 ]]; then marked_recipe="schema-$schema data: $marked_recipe"; short="$name (schema $schema)"; fi
  local entry
  entry=$(TASK=$task RECIPE=$marked_recipe SHORT=$short TRAIN=$commands CHECK=$(basename "$check") \
    EVAL=$(basename "$eval") python -c 'import json, os
print(json.dumps({key.lower(): os.environ[key] for key in ("TASK", "RECIPE", "SHORT", "TRAIN", "CHECK", "EVAL")}))') || return
  flock "$RESULTS/manifest.json" r2diff ablation "$RESULTS/manifest.json" --add-row "$entry" --out "$RESULTS/README.md" \
    --chart "$RESULTS/success.png" || return
  echo "[ablation] $task $name: done"
}
export -f row
RECIPES_TEXT=$(printf '%s\n' "${RECIPES[@]}")  # for row, which runs in a child shell
export RECIPES_TEXT
export DATA_DIR RUN_DIR RESULTS ITERATIONS EPISODES
command -v r2diff > /dev/null || { echo "refinement-ablation: no r2diff on PATH (source .venv/bin/activate after scripts/bootstrap.sh)" >&2; exit 2; }
mkdir -p "$RUN_DIR" "$RESULTS"
[[ -f $RESULTS/manifest.json ]] || printf '%s\n' '{"title": "Refinement levers on top of the cpu default", "rows": []}' > "$RESULTS/manifest.json"

for task in $TASKS; do
  [[ -f $DATA_DIR/$task.h5 ]] || { echo "refinement-ablation: no dataset $DATA_DIR/$task.h5 (r2diff collect)" >&2; exit 2; }
  for recipe in "${RECIPES[@]}"; do
    if [[ -z $ONLY || " $ONLY " == *" ${recipe%% *} "* ]]; then echo "$task $recipe"; fi
  done
done | xargs -r -P "$JOBS" -L 1 bash -c 'row "$@" > "$RUN_DIR/$1-$2.log" 2>&1 || { echo "[ablation] $1 $2 failed: $RUN_DIR/$1-$2.log" >&2; exit 255; }' _
