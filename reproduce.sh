#!/usr/bin/env bash
# Reproduce the paper's tables on the toy world: every row trained, planned at 256 candidates,
# the rollout model swept over 512..8192 candidates, both transfer arms, the benchmark, and one
# results file (results/results.md + results/results.json) built from the runs' JSON outputs.
#
#   bash reproduce.sh              # SEEDS=3 by default; SEEDS=1 bash reproduce.sh for a quick pass
#
# Two kinds of rows, because the dense variants cost ~1.9-2.2 s per training step on 2 CPU cores
# (10-12x ours) and ~17-20 s per planned scene (~30-40x ours):
#  - the MATCHED comparison (claims 1-2): lewm, dino-wm, jepa-wm and ad-e2e-jepa with the same
#    data and the same samples seen (BASE_STEPS x 64), seed 0, planned on the same PLAN_DENSE
#    evenly spaced test scenes;
#  - the MAIN rows (claims 3, 6): ad-e2e-jepa at its defaults, + rollout, and without SIGReg
#    (500 steps: the collapse claim 6 is about shows within them), SEEDS seeds each, planned on
#    the whole test split.
# Wall time on 2 CPU cores, the recipe of the README's Results (72 maps, 3000 + 500 steps, the
# ranking term at the last horizon; WARM=3000x64 RBATCH=32), summed from the measured parts of its
# pass (README "How these numbers were made"): the build ~6 min (generation and vocabulary 3.5,
# encoding the frames once 2-3); matched rows 44 min (the three baselines' training dominates); the
# main rows ~40 min a seed (training 21-23 min, three 660-scene plans 5.5-6 min each); the default
# on the matched scenes 0.4 min; candidate sweep 11 min as six runs, ~5 by its per-scene times as
# the one pass below; transfer 2.4 + 5 min a seed (random, pretrained arm); bench 3.3 min (before
# its alternated timing, ~1 min more by the dense model's 13.6 s a scene there; not re-timed).
# SEEDS=1: ~2 h; SEEDS=3: ~3.5 h. Those hosts had AMX: plan.py and bench.py plan in bf16 there and
# in fp32 on a CPU without native bf16 (--dtype auto), whose plans then differ from the Results
# within bf16's rounding noise; such a host (a Skylake Xeon) ran 2.5-3x slower at everything.
# Today's defaults (WARM=12000x16, RBATCH=16) train each seed's warm start on its own: a rollout row
# is `train.py --rollout`, 20-23 min of training on a Zen 5 EPYC host, where the --init chain's
# rollout phase (500 x 32 on the single-step row) took ~15 min: ~4 h with SEEDS=3 (not run as one
# pass).
#
# Resumable: the ~3.5 h of SEEDS=3 rarely fit one sitting, so rerunning the script after an
# interruption (Ctrl-C, a crash, a closed laptop) picks up where it stopped. A step whose output
# exists is skipped (a training run's train.json, a plan's or transfer's JSON, all written
# atomically and last, so their presence means the step finished); a training run that has a
# checkpoint but no train.json continues from it with `train.py --resume` (bit-exact on CPU, so
# the numbers are those of an uninterrupted run). The data folder rebuilds itself if stale;
# to start over, delete $OUT. Raising SEEDS later reuses the seeds already run.
set -euo pipefail
cd "$(dirname "$0")"
SEEDS=${SEEDS:-3}
BASE_STEPS=${BASE_STEPS:-300}
PLAN_DENSE=${PLAN_DENSE:-20}
SWEEP_SCENES=${SWEEP_SCENES:-25}
OUT=${OUT:-out/repro}
# The training recipe: TRAIN_MAPS training maps (data.py --train-maps) and STEPS single-step steps
# (train.py --max-steps; the rollout rows add 500 after their warm start, WARM below). The defaults
# are data.py's and train.py's defaults (72 and 3000, tested), the recipe of the README's Results.
#   TRAIN_MAPS=24 STEPS=4500 WARM=4500x64 RBATCH=32 RANK="--rank-weight 0" bash reproduce.sh
# (into another OUT) is the recipe that was the default until the fifteenth session, whose tables
# are kept in docs/results-maps24.md.
DEFAULT_TRAIN_MAPS=72
TRAIN_MAPS=${TRAIN_MAPS:-$DEFAULT_TRAIN_MAPS}
STEPS=${STEPS:-3000}
# BATCH: the single-step rows' batch (train.py --batch-size; their peak LR follows as
# 1e-3*sqrt(BATCH/64)), which is also the rollout rows' warm start (the --init chain below is
# `train.py --rollout --warm-steps STEPS --warm-batch-size BATCH`); RANK: the ranking-term flags
# of the rollout rows' phase (README "Training"), by default train.py --rollout's own: the term at
# the last horizon alone, at weight 0.3. The paper's rollout loss alone, the default until the
# twenty-sixth session, whose Results are kept in docs/results-norank.md:
#   RANK="--rank-weight 0" WARM=3000x64 RBATCH=32 OUT=out/repro72 bash reproduce.sh
# the best 72-map recipe with Eq. 13 until the twenty-sixth session, at the 30-minute cap from
# nothing (27:50 to 34:19 on the hosts seen), the term at every horizon on every other step (WARM,
# below: its rollout rows start from its single-step rows):
#   BATCH=32 STEPS=6000 WARM=6000x32 RBATCH=32 RANK="--rank-weight 0.6 --rank-every 2 --no-rank-final" OUT=out/repro-stack bash reproduce.sh
# (train.py DEFAULT_BATCH and DEFAULT_RANK_WEIGHT: the defaults, tested)
DEFAULT_BATCH=64
BATCH=${BATCH:-$DEFAULT_BATCH}
# WARM: the rollout rows' single-step warm start, STEPSxBATCH, by default train.py --rollout's own
# (DEFAULT_WARM_STEPS x DEFAULT_WARM_BATCH: 12000 x 16 since the forty-seventh session, 8000 x 16 in
# the forty-fifth and forty-sixth, tested). When it equals the single-step rows' STEPSxBATCH, the
# rollout rows start from those rows' checkpoints (--init, bit-identical to training the warm start
# again, tested); otherwise each trains its own (`train.py --rollout --warm-steps W
# --warm-batch-size B`). The warm start until the forty-fifth session was the single-step rows
# themselves, so the README's Results (a pass made before it) are regenerated with
#   WARM=3000x64 RBATCH=32 OUT=out/repro bash reproduce.sh
DEFAULT_WARM=12000x16
WARM=${WARM:-$DEFAULT_WARM}
if [[ ! "$WARM" =~ ^[1-9][0-9]*x[1-9][0-9]*$ ]]; then
  echo "error: WARM=\"$WARM\" must be STEPSxBATCH, the warm start's steps and batch (e.g. WARM=12000x16)" >&2
  exit 1
fi
# RBATCH: the rollout rows' batch in their rollout phase (train.py --rollout --batch-size), by default
# train.py --rollout's own (DEFAULT_ROLLOUT_BATCH: 16 since the forty-seventh session, tested). Every
# folder made before then ran 32, so it is recorded only when it is not 32, and the recipes above,
# all older, name RBATCH=32.
DEFAULT_RBATCH=16
RBATCH=${RBATCH:-$DEFAULT_RBATCH}
if [[ ! "$RBATCH" =~ ^[1-9][0-9]*$ ]]; then
  echo "error: RBATCH=\"$RBATCH\" must be a positive integer, the rollout rows' batch (e.g. RBATCH=16)" >&2
  exit 1
fi
DEFAULT_RANK="--rank-weight 0.3 --rank-final"
read -r -a RANK <<< "${RANK:-$DEFAULT_RANK}"
# A RANK that turns the term on names its horizons, so that the knobs below say what was trained
# (before the twenty-sixth session train.py's --rank-weight ranked at every horizon by default).
if [[ "${RANK[*]}" != "--rank-weight 0" && "${RANK[*]}" != *rank-final* ]]; then
  echo "error: RANK=\"${RANK[*]}\" must say which horizons the ranking term ranks: add --rank-final (the" \
       "last alone, train.py's default) or --no-rank-final (every horizon), or give RANK=\"--rank-weight 0\"" >&2
  exit 1
fi
# Its own data folder per recipe (data.py rebuilds a folder whose settings differ, so pointing
# this at another recipe's folder would overwrite it); the default maps' folder is train.py's
# default data/toy, so that the quick start's build is reused.
if [[ "$TRAIN_MAPS" == "$DEFAULT_TRAIN_MAPS" ]]; then DATA=data/toy; else DATA=data/toy-$TRAIN_MAPS; fi
mkdir -p "$OUT" results "$(dirname "$DATA")"
# The README's Results were planned with the plain rollout (model.rollout) in calls of 256
# candidates, before plan.py's defaults became the cached plan_rollout and calls of 512 (the same
# numbers up to bf16 rounding, which depends on the call's shape; 1.28x faster together here): keep
# them, so that this script regenerates those numbers bit for bit. PLAN="" bash reproduce.sh
# (into a new OUT) plans with plan.py's defaults instead.
PLAN_RESULTS="--plain-rollout --batch 256"
read -r -a PLAN <<< "${PLAN-$PLAN_RESULTS}"
# The knobs are part of what $OUT holds: reusing it with other values would mix two experiments.
knobs="BASE_STEPS=$BASE_STEPS PLAN_DENSE=$PLAN_DENSE SWEEP_SCENES=$SWEEP_SCENES"
[[ "${PLAN[*]-}" == "$PLAN_RESULTS" ]] || knobs="$knobs PLAN=${PLAN[*]-}"   # recorded when not the default
knobs="$knobs TRAIN_MAPS=$TRAIN_MAPS STEPS=$STEPS"
# recorded only when not the default, so that the folders made before these knobs stay valid
[[ "$BATCH" == "$DEFAULT_BATCH" ]] || knobs="$knobs BATCH=$BATCH"
# recorded only when the rollout rows have their own warm start: every folder made before WARM
# existed started them from its single-step rows
[[ "$WARM" == "${STEPS}x$BATCH" ]] || knobs="$knobs WARM=$WARM"
[[ "$RBATCH" == 32 ]] || knobs="$knobs RBATCH=$RBATCH"
knobs="$knobs RANK=${RANK[*]}"
if [[ -f "$OUT/knobs" ]]; then
  was=$(cat "$OUT/knobs")
  # A folder made before these two knobs existed (or when they were recorded only if changed)
  # used the 24-map, 4500-step recipe.
  [[ "$was" == *TRAIN_MAPS=* ]] || was="$was TRAIN_MAPS=24 STEPS=4500"
  # One made before RANK was always recorded (the twenty-sixth session) and has none trained its
  # rollout rows with the paper's loss alone, the default then; a RANK recorded then without
  # --rank-final ranked at every horizon.
  [[ "$was" == *RANK=* ]] || was="$was RANK=--rank-weight 0"
  [[ "$was" == *"RANK=--rank-weight 0" || "$was" == *rank-final* ]] || was="$was --no-rank-final"
  if [[ "$was" != "$knobs" ]]; then
    echo "error: $OUT was made with $was, this run has $knobs: pass another OUT=... or delete $OUT" >&2
    exit 1
  fi
fi
echo "$knobs" > "$OUT/knobs"

# train NAME FLAGS...: train OUT/NAME unless it finished; resume it if it was interrupted.
train() {
  local name=$1; shift
  if [[ -f "$OUT/$name/train.json" ]]; then echo "reproduce: $OUT/$name finished, skipped"; return; fi
  local resume=()
  if [[ -f "$OUT/$name/ckpt.pt" ]]; then resume=(--resume); echo "reproduce: resuming $OUT/$name"; fi
  python train.py "$@" --data "$DATA" --out "$OUT" --name "$name" "${resume[@]}"
}
# once JSON COMMAND...: run COMMAND unless its output JSON exists (plan.py, transfer.py, bench.py).
once() {
  local json=$1; shift
  if [[ -f "$json" ]]; then echo "reproduce: $json exists, skipped"; return; fi
  "$@" --json "$json"
}

python data.py --out "$DATA" --train-maps "$TRAIN_MAPS"      # builds $DATA if missing or stale
# Table 1, matched budget: every variant sees BASE_STEPS x 64 samples of the same data.
for m in lewm dino-wm jepa-wm ad-e2e-jepa; do
  train "$m-$BASE_STEPS-s0" --model "$m" --max-steps "$BASE_STEPS" --eval-interval "$BASE_STEPS"
  once "$OUT/$m-$BASE_STEPS-s0/plan_vocab256_test.json" \
    python plan.py "${PLAN[@]}" --ckpt "$OUT/$m-$BASE_STEPS-s0/ckpt.pt" --vocab 256 --scenes "$PLAN_DENSE" --perfect-scenes 5
done
# Table 1 main rows and the SIGReg ablation, SEEDS seeds each, the whole test split.
for seed in $(seq 0 $((SEEDS - 1))); do
  train "ad-e2e-jepa-s$seed" --max-steps "$STEPS" --batch-size "$BATCH" --seed "$seed"
  if [[ "$WARM" == "${STEPS}x$BATCH" ]]; then
    # `train.py --rollout --warm-steps $STEPS --warm-batch-size $BATCH` = the single-step run above
    # + 500 rollout steps; --init reuses that run instead of training its warm-start steps again
    # (bit-identical, tested).
    warm=(--init "$OUT/ad-e2e-jepa-s$seed/ckpt.pt" --max-steps 500 --lr 3e-4)
  else
    warm=(--warm-steps "${WARM%x*}" --warm-batch-size "${WARM#*x}")
  fi
  train "ad-e2e-jepa-rollout-s$seed" --rollout "${warm[@]}" --batch-size "$RBATCH" --seed "$seed" "${RANK[@]}"
  train "ad-e2e-jepa-nosigreg-s$seed" --no-sigreg --max-steps 500 --eval-interval 250 --seed "$seed"
  for run in ad-e2e-jepa ad-e2e-jepa-rollout ad-e2e-jepa-nosigreg; do
    once "$OUT/$run-s$seed/plan_vocab256_test.json" python plan.py "${PLAN[@]}" --ckpt "$OUT/$run-s$seed/ckpt.pt" --vocab 256
  done
done
# Table 1 at a matched budget, last row: the default on the matched rows' scenes (the same
# training wall time as one 300-step dense run).
once "$OUT/ad-e2e-jepa-s0/plan_vocab256_test$PLAN_DENSE.json" \
  python plan.py "${PLAN[@]}" --ckpt "$OUT/ad-e2e-jepa-s0/ckpt.pt" --vocab 256 --scenes "$PLAN_DENSE" --perfect-scenes 5
# Table 1, lower part: more candidates for the rollout model (seed 0), on SWEEP_SCENES scenes, as the
# paper sweeps its + rollout model (passes before the sixteenth session swept the single-step
# model into ad-e2e-jepa-sweep-s0; report.py shows that sweep too where it exists).
# One pass plans all six sizes: each scene's rollout covers the 8192 anchors (which hold every
# smaller size's) and each size picks among its own, the costs bit for bit those of six separate
# runs in calls of 256 (tested), in under half their time. The largest size's JSON is written last.
once "$OUT/ad-e2e-jepa-rollout-sweep-s0/plan_vocab8192_test.json" \
  python plan.py "${PLAN[@]}" --ckpt "$OUT/ad-e2e-jepa-rollout-s0/ckpt.pt" --vocab 256,512,1024,2048,4096,8192 \
    --scenes "$SWEEP_SCENES" --perfect-scenes 0 --json "$OUT/ad-e2e-jepa-rollout-sweep-s0/plan_vocab{vocab}_test.json"
# Table 3: transfer, both arms, SEEDS seeds each (rerun if an earlier pass used another SEEDS).
for arm in pretrained random; do
  j="$OUT/transfer_$arm/transfer.json"
  if [[ -f "$j" ]] && ! python -c "import json, sys; sys.exit(len(json.load(open(sys.argv[1]))['seeds']) != $SEEDS)" "$j"; then
    rm "$j"
  fi
  once "$j" \
    python transfer.py --projector "$arm" --ckpt "$OUT/ad-e2e-jepa-rollout-s0/ckpt.pt" --seeds "$SEEDS" --out "$OUT/transfer_$arm"
done
once "$OUT/bench.json" python bench.py

# One results file (results/results.md + results/results.json), every number read from the runs'
# JSON outputs: mean +- std over seeds per row. report.py can rebuild it at any time.
python report.py "$OUT"
