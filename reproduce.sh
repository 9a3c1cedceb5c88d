#!/usr/bin/env bash
# Reproduce the paper's tables on the toy world: every row trained, planned at 256 candidates,
# the default model swept over 512..8192 candidates, both transfer arms, the benchmark, and one
# results file (results/results.md + results/results.json) built from the runs' JSON outputs.
#
#   bash reproduce.sh              # SEEDS=3 by default; SEEDS=1 bash reproduce.sh for a quick pass
#
# Two kinds of rows, because the dense variants cost ~2.8 s per training step on 2 CPU cores
# (18x ours) and ~22 s per planned scene (47x ours):
#  - the MATCHED comparison (claims 1-2): lewm, dino-wm, jepa-wm and ad-e2e-jepa with the same
#    data and the same samples seen (BASE_STEPS x 64), seed 0, planned on the same PLAN_DENSE
#    evenly spaced test scenes;
#  - the MAIN rows (claims 3, 6): ad-e2e-jepa at its defaults, + rollout, and without SIGReg
#    (500 steps: the collapse claim 6 is about shows within them), SEEDS seeds each, planned on
#    the whole test split.
# Wall time on 2 CPU cores, measured (SEEDS=1, one run from a fresh clone, the dataset already
# built; its build adds ~3 min): matched rows 52.5 min (the three dense-ish baselines' training
# dominates); the main rows of one seed 53.6 min (training 26 min, three 660-scene plans ~9 min
# each); the default on the matched scenes 0.5 min; candidate sweep 14.8 min; transfer 6 min;
# bench 3.3 min; total 129 min + 0.5. SEEDS=3 adds two more seeds of the main rows and of the
# transfer arms: ~4.1 h in all.
set -euo pipefail
cd "$(dirname "$0")"
SEEDS=${SEEDS:-3}
BASE_STEPS=${BASE_STEPS:-300}
PLAN_DENSE=${PLAN_DENSE:-20}
SWEEP_SCENES=${SWEEP_SCENES:-25}
OUT=${OUT:-out/repro}
mkdir -p "$OUT" results

python data.py                                              # builds data/toy if missing or stale
# Table 1, matched budget: every variant sees BASE_STEPS x 64 samples of the same data.
for m in lewm dino-wm jepa-wm ad-e2e-jepa; do
  python train.py --model "$m" --max-steps "$BASE_STEPS" --eval-interval "$BASE_STEPS" --out "$OUT" --name "$m-$BASE_STEPS-s0"
  python plan.py --ckpt "$OUT/$m-$BASE_STEPS-s0/ckpt.pt" --vocab 256 --scenes "$PLAN_DENSE" --perfect-scenes 5
done
# Table 1 main rows and the SIGReg ablation, SEEDS seeds each, the whole test split.
for seed in $(seq 0 $((SEEDS - 1))); do
  python train.py                     --seed "$seed" --out "$OUT" --name "ad-e2e-jepa-s$seed"
  # `train.py --rollout` = the single-step run above + 500 rollout steps; --init reuses that run
  # instead of training its 4500 warm-start steps again (bit-identical, tested).
  python train.py --rollout --init "$OUT/ad-e2e-jepa-s$seed/ckpt.pt" --max-steps 500 --lr 3e-4 \
                                      --seed "$seed" --out "$OUT" --name "ad-e2e-jepa-rollout-s$seed"
  python train.py --no-sigreg --max-steps 500 --eval-interval 250 --seed "$seed" --out "$OUT" --name "ad-e2e-jepa-nosigreg-s$seed"
  for run in ad-e2e-jepa ad-e2e-jepa-rollout ad-e2e-jepa-nosigreg; do
    python plan.py --ckpt "$OUT/$run-s$seed/ckpt.pt" --vocab 256
  done
done
# Table 1 at a matched budget, last row: the default on the matched rows' scenes (the same
# training wall time as one 300-step dense run).
python plan.py --ckpt "$OUT/ad-e2e-jepa-s0/ckpt.pt" --vocab 256 --scenes "$PLAN_DENSE" --perfect-scenes 5 \
  --json "$OUT/ad-e2e-jepa-s0/plan_vocab256_test$PLAN_DENSE.json"
# Table 1, lower part: more candidates for the default model (seed 0), on SWEEP_SCENES scenes.
for n in 256 512 1024 2048 4096 8192; do
  python plan.py --ckpt "$OUT/ad-e2e-jepa-s0/ckpt.pt" --vocab "$n" --scenes "$SWEEP_SCENES" --perfect-scenes 0 \
    --json "$OUT/ad-e2e-jepa-sweep-s0/plan_vocab${n}_test.json"
done
# Table 3: transfer, both arms, SEEDS seeds each.
python transfer.py --projector pretrained --ckpt "$OUT/ad-e2e-jepa-rollout-s0/ckpt.pt" --seeds "$SEEDS" --out "$OUT/transfer_pretrained"
python transfer.py --projector random     --ckpt "$OUT/ad-e2e-jepa-rollout-s0/ckpt.pt" --seeds "$SEEDS" --out "$OUT/transfer_random"
python bench.py --json "$OUT/bench.json"

# One results file (results/results.md + results/results.json), every number read from the runs'
# JSON outputs: mean +- std over seeds per row. report.py can rebuild it at any time.
python report.py "$OUT"
