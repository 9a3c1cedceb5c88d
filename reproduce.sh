#!/usr/bin/env bash
# Reproduce the paper's tables on the toy world: every row trained, planned at 256 candidates,
# the rollout model swept over 512..8192 candidates, both transfer arms, the benchmark, and one
# results file (results/results.md + results/results.json) built from the runs' JSON outputs.
#
#   bash reproduce.sh              # SEEDS=3 by default; SEEDS=1 bash reproduce.sh for a quick pass
#
# Wall time on 2 CPU cores: not measured end to end. Per seed: ~12 min per single-step
# ad-e2e-jepa run (4500 steps), ~20 min for --rollout, ~8 min per 660-scene plan, and the dense
# variants (jepa-wm, dino-wm: 16x the tokens) several times more per training step; expect many
# hours with SEEDS=3. The dense variants also dominate planning, so they plan on PLAN_DENSE
# scenes only, as the paper evaluates DINO-WM / JEPA-WM on a 100-scene subset.
set -euo pipefail
cd "$(dirname "$0")"
SEEDS=${SEEDS:-3}
PLAN_DENSE=${PLAN_DENSE:-50}
OUT=${OUT:-out/repro}
mkdir -p "$OUT" results

python data.py                                              # builds data/toy if missing or stale
for seed in $(seq 0 $((SEEDS - 1))); do
  # Table 1 rows. Same data and the same number of samples seen for every variant (the dense
  # variants are slower per step, not trained for fewer samples).
  python train.py --model lewm        --seed "$seed" --out "$OUT" --name "lewm-s$seed"
  python train.py --model dino-wm     --seed "$seed" --out "$OUT" --name "dino-wm-s$seed"
  python train.py --model jepa-wm     --seed "$seed" --out "$OUT" --name "jepa-wm-s$seed"
  python train.py                     --seed "$seed" --out "$OUT" --name "ad-e2e-jepa-s$seed"
  python train.py --rollout           --seed "$seed" --out "$OUT" --name "ad-e2e-jepa-rollout-s$seed"
  python train.py --no-sigreg         --seed "$seed" --out "$OUT" --name "ad-e2e-jepa-nosigreg-s$seed"
  for run in lewm ad-e2e-jepa ad-e2e-jepa-rollout ad-e2e-jepa-nosigreg; do
    python plan.py --ckpt "$OUT/$run-s$seed/ckpt.pt" --vocab 256
  done
  for run in dino-wm jepa-wm; do
    python plan.py --ckpt "$OUT/$run-s$seed/ckpt.pt" --vocab 256 --scenes "$PLAN_DENSE"
  done
done
# Table 1, lower part: more candidates for the rollout model (seed 0).
for n in 512 1024 2048 4096 8192; do
  python plan.py --ckpt "$OUT/ad-e2e-jepa-rollout-s0/ckpt.pt" --vocab "$n" --perfect-scenes 0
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
