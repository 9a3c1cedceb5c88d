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
# Wall time on 2 CPU cores, from the parts measured one by one (README): data ~3 min; matched
# rows ~42 min training + ~17 min planning; per seed of the main rows ~12 + 7.5 + 1.5 min
# training + ~3 x 6 min planning; candidate sweep ~12 min; transfer ~2 min per seed and arm;
# bench ~2.5 min. SEEDS=1: ~2 h; SEEDS=3: ~3.4 h. It was not run end to end in one go.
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
# Table 1, lower part: more candidates for the default model (seed 0), on SWEEP_SCENES scenes.
for n in 256 512 1024 2048 4096 8192; do
  python plan.py --ckpt "$OUT/ad-e2e-jepa-s0/ckpt.pt" --vocab "$n" --scenes "$SWEEP_SCENES" --perfect-scenes 0 \
    --json "$OUT/ad-e2e-jepa-sweep-s0/plan_vocab${n}_test.json"
done
# Table 3: transfer, both arms, SEEDS seeds each.
python transfer.py --projector pretrained --ckpt "$OUT/ad-e2e-jepa-rollout-s0/ckpt.pt" --seeds "$SEEDS" --out "$OUT/transfer_pretrained"
python transfer.py --projector random     --ckpt "$OUT/ad-e2e-jepa-rollout-s0/ckpt.pt" --seeds "$SEEDS" --out "$OUT/transfer_random"
python bench.py --json "$OUT/bench.json"

# One results file from the JSON outputs: mean +- std over seeds per row.
python - "$OUT" <<'EOF'
import glob, json, os, sys
import numpy as np
out = sys.argv[1]
keys = ["epdms", "epdms_dagger", "time_s", "fde", "dx", "dy", "dtheta_deg", "hit1", "hit5",
        "nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec"]
rows = {}
for path in sorted(glob.glob(f"{out}/*-s*/plan_vocab*_test.json")):
    r = json.load(open(path))
    run = os.path.basename(os.path.dirname(path)).rsplit("-s", 1)[0]
    rows.setdefault(f"{run} @{r['vocab']}", []).append(r)
table = {}
lines = ["| row | " + " | ".join(keys) + " | seeds |", "|---" * (len(keys) + 2) + "|"]
for name, rs in rows.items():
    cells, table[name] = [], {}
    for k in keys:
        v = [x[k] for x in rs if x.get(k) is not None]
        table[name][k] = [float(np.mean(v)), float(np.std(v))] if v else None
        cells.append(f"{np.mean(v):.1f} ± {np.std(v):.1f}" if v else "-")
    lines.append(f"| {name} | " + " | ".join(cells) + f" | {len(rs)} |")
for arm in ("pretrained", "random"):
    p = f"{out}/transfer_{arm}/transfer.json"
    if os.path.exists(p):
        r = json.load(open(p))
        table[f"transfer {arm}"] = r
        lines.append(f"| transfer {arm} | EPDMS {r['epdms']:.1f} ± {r.get('std', {}).get('epdms', 0):.1f} |")
os.makedirs("results", exist_ok=True)
json.dump(table, open("results/results.json", "w"), indent=1)
open("results/results.md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
EOF
