"""
report.py -- one results file from the runs reproduce.sh leaves in its output folder.

  python report.py out/repro                # writes results/results.md and results/results.json
  python report.py out/repro --md RESULTS.md --json RESULTS.json

Nothing here trains or plans: every number is read from the JSON (and checkpoint histories) that
train.py, plan.py, transfer.py and bench.py wrote, so the tables can be rebuilt at any time and
say exactly what the runs measured. The folder layout it reads is reproduce.sh's:

  <out>/<variant>-<steps>-s0/            the matched-budget rows (lewm, dino-wm, jepa-wm, ad-e2e-jepa)
      train.json, plan_vocab256_test.json
  <out>/ad-e2e-jepa-s<seed>/             the main rows, one folder a seed, each with train.json,
  <out>/ad-e2e-jepa-rollout-s<seed>/     ckpt.pt (its history holds every evaluation) and
  <out>/ad-e2e-jepa-nosigreg-s<seed>/    plan_vocab256_test.json (the whole test split)
  <out>/ad-e2e-jepa-s0/plan_vocab256_test<n>.json   the default model on the matched rows' n scenes
  <out>/ad-e2e-jepa-rollout-sweep-s0/plan_vocab<N>_test.json   the candidate sweep (the rollout model;
                                                 ad-e2e-jepa-sweep-s0: the single-step model's, older passes)
  <out>/transfer_{pretrained,random}/transfer.json     Table 3
  <out>/bench.json                                     the speed table

Where a seed ran more than once, a cell is "mean ± std" over seeds (population std, ddof 0, as
np.std). A file that is missing is listed under "missing" rather than skipped silently.
"""
import argparse
import glob
import json
import os
import re
import sys

import numpy as np

from metrics import KEYS as SUB      # the EPDMS sub-metrics in Table 4's column order (numpy only)

# The main rows; {steps}, {warm} and {flags} are filled in from the run's own train.json
# (reproduce.sh's STEPS, WARM and RANK knobs).
MAIN = (("ad-e2e-jepa", "AD-E2E-JEPA (`train.py`: {steps} single-step steps)"),
        ("ad-e2e-jepa-rollout", "+ rollout (`train.py --rollout{flags}`: {warm}+ {steps} rollout steps of batch {batch})"),
        ("ad-e2e-jepa-nosigreg", "without SIGReg (`--no-sigreg`, {steps} steps)"))
MATCHED = ("lewm", "dino-wm", "jepa-wm", "ad-e2e-jepa")
# train.py --rollout's ranking-term settings by default (train.DEFAULT_RANK_WEIGHT and its flags'
# defaults; tested equal), and what a config made before a key existed had (--rank-final came in
# the twenty-fifth session: ranking at every horizon; before the term existed its weight was 0).
RANK_DEFAULTS = dict(rank_weight=0.3, rank_final=True, rank_horizon=8, rank_every=1, rank_negatives=3, rank_hard=0,
                     rank_hard_yaw=0.06, rank_temp=0.1)
RANK_MISSING = dict(RANK_DEFAULTS, rank_weight=0.0, rank_final=False)
# train.py --rollout's warm start and batch by default (train.DEFAULT_WARM_STEPS x DEFAULT_WARM_BATCH
# and DEFAULT_ROLLOUT_BATCH, tested)
WARM_DEFAULT = (12000, 16)
ROLLOUT_BATCH_DEFAULT = 16


def warm_of(config):
    """A --rollout run's own warm start, as (flags on top of `train.py --rollout`, the label's words):
    ('', '') for a run started from another (reproduce.sh's --init chain from the single-step row
    above it, or --warm-steps 0), else its steps x batch, spelled out as flags where not the default."""
    w, b = config.get("warm_steps", 0), config.get("warm_batch_size", 64)
    if not w:
        return "", ""
    flags = "" if (w, b) == WARM_DEFAULT else f" --warm-steps {w} --warm-batch-size {b}"
    return flags, f"a {w} × {b} single-step warm start "


def batch_flag(config):
    """' --batch-size B' for a --rollout run whose batch is not train.py --rollout's default (every
    run before the forty-seventh session: 32), else ''."""
    b = config["batch_size"]
    return "" if b == ROLLOUT_BATCH_DEFAULT else f" --batch-size {b}"


def rank_flags(config):
    """The flags that give a --rollout run's ranking term on top of `train.py --rollout`: '' for the
    default, ' --rank-weight 0' for the paper's rollout loss alone (the default before the
    twenty-sixth session), else each setting that differs, so that a row's label is its command."""
    c = {k: config.get(k, v) for k, v in RANK_MISSING.items()}
    if c["rank_weight"] == 0:
        return " --rank-weight 0"
    flags = []
    for k, v in c.items():
        if k == "rank_final":               # implied by a horizon below 8, else spelled out when off
            if not v and c["rank_horizon"] == RANK_DEFAULTS["rank_horizon"]:
                flags.append("--no-rank-final")
        elif v != RANK_DEFAULTS[k]:
            flags.append(f"--{k.replace('_', '-')} {v:g}")
    return "".join(" " + f for f in flags)


def load(path, missing):
    """The JSON at path, or None (and path noted in missing) when the run did not write it."""
    if not os.path.exists(path):
        missing.append(path)
        return None
    with open(path) as fh:
        return json.load(fh)


def stats(values):
    """[mean, std, n] of the non-None values, or None when there are none."""
    v = [float(x) for x in values if x is not None]
    return [float(np.mean(v)), float(np.std(v)), len(v)] if v else None


def cell(s, digits=1):
    """'55.7' for one value, '55.7 ± 0.4' for several, '–' for none."""
    if s is None:
        return "–"
    m, sd, n = s
    return f"{m:.{digits}f}" if n == 1 else f"{m:.{digits}f} ± {sd:.{digits}f}"


def se(p, key, digits):
    """' ± SE' of a plan's mean over its scenes (the standard error, std/sqrt(n), ddof 1), from its
    per-scene values; '' for a plan that did not store them (plan.py before the twenty-seventh session)."""
    v = p.get("per_scene", {}).get(key)
    return f" ± {np.std(v, ddof=1) / np.sqrt(len(v)):.{digits}f}" if v and len(v) > 1 else ""


def paired(p, ref, key, digits):
    """Plan p minus plan ref, scene by scene (the same scenes), as 'mean ± SE'; '–' for ref itself or
    without per-scene values. Paired, the scene-to-scene spread cancels: what is left is the effect of
    the difference between the two runs (here, the number of candidates)."""
    a, b = (q.get("per_scene", {}) for q in (p, ref))
    if p is ref or key not in a or key not in b or a["scene"] != b["scene"]:
        return "–"
    d = np.asarray(a[key]) - np.asarray(b[key])
    return f"{d.mean():+.{digits}f} ± {d.std(ddof=1) / np.sqrt(len(d)):.{digits}f}"


def md_table(header, rows):
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] +
                     ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def seeds_of(out, run):
    """The seeds reproduce.sh trained for one main row: <out>/<run>-s<seed>/."""
    found = []
    for d in glob.glob(os.path.join(out, f"{run}-s*")):
        m = re.fullmatch(re.escape(run) + r"-s(\d+)", os.path.basename(d))
        if m:
            found.append(int(m.group(1)))
    return sorted(found)


def eval_history(run_dir):
    """The evaluations a run logged ({step: entry}), from its checkpoint (train.json keeps only the
    last). Needs torch only here, so the rest of the report works without it."""
    path = os.path.join(run_dir, "ckpt.pt")
    if not os.path.exists(path):
        return {}
    import torch
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    return {h["step"]: h for h in ckpt.get("history", []) if "eff_rank" in h}


PLAN_COLS = (("epdms", 1), ("epdms_dagger", 1), ("time_s", 2), ("fde", 2), ("dx", 2), ("dy", 2),
             ("dtheta_deg", 1), ("hit1", 1), ("hit5", 1))
PLAN_HEAD = ["EPDMS", "EPDMS†", "time (s)", "FDE", "Δx", "Δy", "Δθ (°)", "hit@1 (%)", "hit@5 (%)"]


def report(out):
    missing, res, md = [], {}, [f"# Results from `{out}`\n"]

    # --- Table 1 and Table 4, the main rows: mean ± std over the seeds --------------------------
    main, ref = {}, None
    for run, label in MAIN:
        seeds = seeds_of(out, run)
        plans = [load(os.path.join(out, f"{run}-s{s}", "plan_vocab256_test.json"), missing) for s in seeds]
        plans = [p for p in plans if p]
        if not plans:
            continue
        keys = [k for k, _ in PLAN_COLS] + list(SUB) + ["cost_rank_corr", "scenes", "goal_dist"]
        t = load(os.path.join(out, f"{run}-s{seeds[0]}", "train.json"), missing)
        wflags, warm = warm_of(t["config"]) if t else ("", "")
        label = label.format(steps=t["config"]["max_steps"] if t else "?", warm=warm,
                             batch=t["config"]["batch_size"] if t else "?",
                             flags=wflags + batch_flag(t["config"]) + rank_flags(t["config"]) if t else "")
        main[run] = dict(label=label, seeds=len(plans), **{k: stats([p.get(k) for p in plans]) for k in keys})
        if ref is None:
            ref = plans[0]                       # reference rows: the same test scenes for every plan
    res["table1"] = main
    rows = [[r["label"], r["seeds"]] + [cell(r[k], d) for k, d in PLAN_COLS] for r in main.values()]
    if ref:
        res["table1_reference"] = ref["baselines"]
        for name, b in ref["baselines"].items():
            rows.append([name, "–"] + [cell(stats([b.get(k)]), d) for k, d in PLAN_COLS])
        md += [f"## Table 1: zero-shot planning, test split ({ref['scenes']} scenes, mean goal distance "
               f"{ref['goal_dist']:.1f} m), 256 candidates\n"]
    md += [md_table(["method", "seeds"] + PLAN_HEAD, rows), ""]
    corr = [f"{r['label'].split(' (')[0]} {cell(r['cost_rank_corr'], 2)}" for r in main.values()]
    md += ["Rank correlation of the learned costs with the perfect world model's: " + "; ".join(corr) + ".\n"]
    rows = [[r["label"]] + [cell(r[k]) for k in SUB] + [cell(r["epdms"])] for r in main.values()]
    if ref:
        rows += [[n] + [cell(stats([b.get(k)])) for k in SUB] + [cell(stats([b["epdms"]]))] for n, b in ref["baselines"].items()]
    md += ["## Table 4: EPDMS sub-metrics, same runs\n", md_table(["method"] + [k.upper() for k in SUB] + ["EPDMS"], rows), ""]

    # --- training: wall time and final validation of every run -----------------------------------
    rows, res["training"] = [], {}
    for d in sorted(glob.glob(os.path.join(out, "*-s*", "train.json"))):
        t = load(d, missing)
        name, f = os.path.basename(os.path.dirname(d)), t["final"]
        res["training"][name] = f
        rows.append([name, f["step"], f.get("wall_s", "–"), f"{f['val_loss']:.3f}", f"{f.get('copy_mse', float('nan')):.3f}",
                     f"{f.get('act_hit1', float('nan')):.0f} / {f.get('act_hit5', float('nan')):.0f}",
                     f"{f['eff_rank']:.1f} / {f['dim']}"])
    md += ["## Training (final evaluation of every run)\n",
           md_table(["run", "steps", "wall (s)", "val loss", "copy-last-frame", "action ranking hit@1/5 (%)",
                     "effective rank / dim"], rows), ""]

    # --- Table 1 at a matched budget --------------------------------------------------------------
    rows, res["matched"] = [], {}
    for m in MATCHED:
        dirs = [d for d in glob.glob(os.path.join(out, f"{m}-*-s0")) if re.fullmatch(re.escape(m) + r"-\d+-s0", os.path.basename(d))]
        for d in sorted(dirs):
            t, p = load(os.path.join(d, "train.json"), missing), load(os.path.join(d, "plan_vocab256_test.json"), missing)
            if not (t and p):
                continue
            res["matched"][os.path.basename(d)] = dict(train=t["final"], plan=p)
            rows.append(matched_row(m, t["final"], p))
    # the single-step default (about one dense run's training wall time) on the same scenes
    for path in sorted(glob.glob(os.path.join(out, "ad-e2e-jepa-s0", "plan_vocab256_test[0-9]*.json"))):
        t, p = load(os.path.join(out, "ad-e2e-jepa-s0", "train.json"), missing), load(path, missing)
        res["matched"]["ad-e2e-jepa-s0 (" + os.path.basename(path) + ")"] = dict(train=t["final"], plan=p)
        rows.append(matched_row("ad-e2e-jepa (default)", t["final"], p))
    if res["matched"]:
        any_plan = next(iter(res["matched"].values()))["plan"]
        for name in ("constant velocity", "random candidate"):
            b = any_plan["baselines"][name]
            rows.append([name, "–", "–", "–", "–", f"{b['epdms']:.1f}", f"{b['epdms_dagger']:.1f}", f"{b['fde']:.2f}",
                         f"{b['dx']:.2f} / {b['dy']:.2f}", f"{b['dtheta_deg']:.1f}", "–", "–", "–"])
        md += [f"## Table 1 at a matched budget ({any_plan['scenes']} test scenes, 256 candidates)\n",
               md_table(["method", "steps × 64", "training wall (s)", "val loss / copy-last-frame",
                         "action ranking hit@1/5 (%)", "EPDMS", "EPDMS†", "FDE", "Δx / Δy", "Δθ (°)", "hit@1/5 (%)",
                         "rank corr.", "plan s / scene"], rows), ""]

    # --- Table 1, lower part: more candidates ------------------------------------------------------
    # The rollout model's sweep (what reproduce.sh runs); the single-step model's where an earlier
    # pass made it (reproduce.sh swept that model until the sixteenth session).
    for folder, key, model, required in (("ad-e2e-jepa-rollout-sweep-s0", "sweep", "the `--rollout` model", True),
                                         ("ad-e2e-jepa-sweep-s0", "sweep_single_step", "the single-step model", False)):
        rows, res[key], first, one_pass = [], {}, None, None
        for path in sorted(glob.glob(os.path.join(out, folder, "plan_vocab*_test.json")),
                           key=lambda p: int(re.search(r"vocab(\d+)", p).group(1))):
            p = load(path, missing)
            res[key][p["vocab"]] = p
            first = first or p                         # the smallest size: the paired differences' reference
            one_pass = p.get("sweep", one_pass)        # plan.py --vocab 256,...,8192: all sizes in one pass
            rows.append([p["vocab"], f"{p['epdms']:.1f}" + se(p, "epdms", 1), f"{p['epdms_dagger']:.1f}",
                         f"{p['fde']:.2f}" + se(p, "fde", 2), paired(p, first, "epdms", 1), paired(p, first, "fde", 2),
                         f"{p['hit1']:.0f} / {p['hit5']:.0f}", "–" if p["time_s"] is None else f"{p['time_s']:.2f}",
                         f"{p['baselines']['pose oracle']['fde']:.2f}"])
        if required and not rows:                      # reproduce.sh's sweep: its first plan is missing
            missing.append(os.path.join(out, folder, "plan_vocab256_test.json"))
        if rows:
            md += [f"## More candidates, {model} (seed 0, {p['scenes']} test scenes)\n",
                   md_table(["N", "EPDMS", "EPDMS†", "FDE (m)", f"ΔEPDMS vs {first['vocab']}",
                             f"ΔFDE vs {first['vocab']} (m)", "hit@1/5 (%)", "s / scene", "pose oracle FDE (m)"], rows),
                   "", "± the standard error of the mean over the scenes; Δ: the paired difference with the first "
                       "row on the same scenes (± its standard error)."
                   + (f" One pass planned every size (`plan.py --vocab {','.join(map(str, one_pass['sizes']))}`: "
                      f"{one_pass['candidates']} candidates per scene, each size picking among its own), so no "
                      f"size's own time was measured: the speed table times each." if one_pass else ""), ""]

    # --- Table 3: imitation learning on the frozen encoder ---------------------------------------
    rows, res["transfer"] = [], {}
    for arm in ("random", "pretrained"):
        r = load(os.path.join(out, f"transfer_{arm}", "transfer.json"), missing)
        if not r:
            continue
        res["transfer"][arm] = r
        sd, n = r.get("std", {}), len(r["seeds"])
        rows.append([f"{arm} projector ({n} seed{'s' if n > 1 else ''})"] +
                    [f"{r[k]:.1f}" if r.get(k) is not None else "–" for k in SUB] +
                    [cell([r[k], sd.get(k, 0.0), n], d) for k, d in (("epdms", 1), ("epdms_dagger", 1), ("fde", 2))] +
                    [r.get("wall_s", "–")])
        blind = r["baselines"].get("command-mean trajectory")
    if rows:
        rows.append(["command-mean trajectory (blind)"] + [f"{blind[k]:.1f}" if blind.get(k) is not None else "–" for k in SUB] +
                    [f"{blind['epdms']:.1f}", f"{blind['epdms_dagger']:.1f}", f"{blind['fde']:.2f}", "–"])
        md += ["## Table 3: imitation learning on the frozen encoder (test split)\n",
               md_table(["method"] + [k.upper() for k in SUB] + ["EPDMS", "EPDMS†", "FDE", "wall (s)"], rows), ""]

    # --- claim 6: SIGReg against dimensional collapse --------------------------------------------
    rows, res["sigreg"] = [], {}
    hist = {run: [eval_history(os.path.join(out, f"{run}-s{s}")) for s in seeds_of(out, run)]
            for run in ("ad-e2e-jepa-nosigreg", "ad-e2e-jepa")}
    for step in sorted(set().union(*[h.keys() for h in hist["ad-e2e-jepa-nosigreg"]])):
        entry = {}
        for run, hs in hist.items():
            got = [h[step] for h in hs if step in h]
            entry[run] = {k: stats([g[k] for g in got]) for k in ("eff_rank", "z_std", "z_std_min")} if got else None
        res["sigreg"][step] = entry
        dim = next(h[step]["dim"] for h in hist["ad-e2e-jepa-nosigreg"] if step in h)
        rows.append([step] + [cell(e["eff_rank"]) + f" / {dim}" if e else "–" for e in entry.values()] +
                    [cell(e["z_std"], 2) if e else "–" for e in entry.values()])
    if rows:
        md += ["## SIGReg ablation: effective rank and per-dimension std of the projected latents (val)\n",
               md_table(["step", "eff. rank, no SIGReg", "eff. rank, SIGReg", "std, no SIGReg", "std, SIGReg"], rows), ""]

    # --- speed -------------------------------------------------------------------------------------
    b = load(os.path.join(out, "bench.json"), missing)
    if b:
        res["bench"] = b
        rows = [[r["model"], r["vocab"], f"{r['time_s']:.3f}", f"{r['rollout_gflops']:.0f}", f"{100 * r['mfu']:.1f}"] for r in b["plan"]]
        md += ["## Speed (`bench.py`)\n", md_table(["model", "N", "s / scene", "rollout GFLOP/s",
                                                       f"% of {b.get('dtype', 'bf16')} matmul peak"], rows), "",
               f"Speedup over JEPA-WM: {', '.join(f'{v:.1f}x at N = {k}' for k, v in b['speedup_vs_jepa_wm'].items())}"
               # the two timed alternately (bench.py since the fortieth session): the ratio the host's drift cancels from
               + (f" ({b['paired_speedup_vs_jepa_wm']['eager']['speedup']:.1f}x paired at N = "
                  f"{b['paired_speedup_vs_jepa_wm']['vocab']})" if "paired_speedup_vs_jepa_wm" in b else "") + "; "
               f"matmul peak {b['matmul_gflops_float32']:.0f} GFLOP/s fp32, {b['matmul_gflops_bfloat16']:.0f} bf16; "
               f"training step {1000 * b['train']['step_s']:.0f} ms ({b['train']['samples_per_s']:.0f} samples/s, "
               f"{100 * b['train']['mfu_fp32']:.1f} % of the fp32 peak); peak memory {b['peak_memory_mb']:.0f} MB.\n"]

    res["missing"] = missing
    if missing:
        md += ["## Missing\n"] + [f"- `{m}`" for m in missing] + [""]
    return res, "\n".join(md)


def matched_row(name, t, p):
    return [name, t["step"], t.get("wall_s", "–"), f"{t['val_loss']:.3f} / {t['copy_mse']:.3f}",
            f"{t['act_hit1']:.0f} / {t['act_hit5']:.0f}", f"{p['epdms']:.1f}", f"{p['epdms_dagger']:.1f}", f"{p['fde']:.2f}",
            f"{p['dx']:.2f} / {p['dy']:.2f}", f"{p['dtheta_deg']:.1f}", f"{p['hit1']:.0f} / {p['hit5']:.0f}",
            f"{p['cost_rank_corr']:.2f}" if p.get("cost_rank_corr") is not None else "–", f"{p['time_s']:.2f}"]


def write_atomic(path, text):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".tmp", "w") as fh:
        fh.write(text)
    os.replace(path + ".tmp", path)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="Build results.md / results.json from a reproduce.sh output folder.")
    ap.add_argument("out", nargs="?", default="out/repro", help="the folder reproduce.sh wrote (its OUT)")
    ap.add_argument("--md", default="results/results.md")
    ap.add_argument("--json", default="results/results.json")
    args = ap.parse_args()
    if not os.path.isdir(args.out):
        sys.exit(f"error: {args.out} is not a folder: run `bash reproduce.sh` first, or pass the OUT it used")
    res, md = report(args.out)
    write_atomic(args.json, json.dumps(res, indent=1, default=str))
    write_atomic(args.md, md)
    print(md)
    if res["missing"]:
        print(f"note: {len(res['missing'])} expected file(s) missing (listed above)", file=sys.stderr)
    print(f"wrote {args.md} and {args.json}")
