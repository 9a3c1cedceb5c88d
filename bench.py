"""
bench.py -- how fast do we plan and train, and how close is that to the machine's matmul peak?

  python bench.py                       # CPU: planning 256..8192 candidates, training step
  python bench.py --dense-max 512       # largest vocabulary to time for the dense jepa-wm
  python bench.py --compile --profile   # + a compiled planner row and the eager op profile
  python bench.py --vocab 256 --dense-max 0 --against /tmp/model_old.py   # did my model.py change speed it up?
  python bench.py --img 128x256 --vocab 32 --dense-max 32   # planning at a 16x32 patch grid (4x the toy's)

Prints a table and writes bench.json. All figures come from this one run (the machine is
shared and noisy: compare ratios measured together, not numbers from different runs).
  * matmul peak: a 2048^3 matmul in fp32 (and bf16), the yardstick for "MFU".
  * planning: median time per scene of plan.plan_costs (encode K+2 frames, roll out N
    candidates F steps, Eq. 13 cost) for ad-e2e-jepa and the dense jepa-wm at the same
    predictor width; the speedup at equal N is the paper's headline (~100x on an A100).
    Both with model.plan_rollout (plan.py's default) and, at the first N, model.rollout
    (plan.py --plain-rollout): what the shared-frame cache and the last-frame-only block save.
    The two models are also timed alternately at the first N: the paired speedup, which the
    host's drift between the rows cancels from.
  * achieved FLOP/s of the rollout (analytic FLOPs of the rollout that ran / time) and of a
    training step.
  * the ranking term's wrong futures (train.py --rank-weight): their rollout with and without the
    shared context; SIGReg's trig sums in cache-sized chunks against the whole tensor at once.
  * a whole rollout-phase step: plain (--rank-weight 0), with the ranking term at every horizon
    and at the last alone (train.py --rollout's default), each alternated with the plain one.
  * peak memory (max RSS on CPU, max allocated on CUDA).
  * --compile: the same planner with a torch.compile'd predictor (plan.py --compile), same run,
    and the dense jepa-wm compiled at the first N: the speedup with both compiled;
    --profile: the eager rollout's self time per aten op (where the time goes);
    --against: this model.py against another version of it, calls alternated in one process;
    --img: the planning rows at another frame size (more patches: the dense model's attention
    grows with their square, the compact model's tokens stay 16x fewer; the training rows keep the toy's).
Timings do not depend on the weights, so untrained models are used.
"""
import argparse
import json
import os
import resource
import time

import numpy as np
import torch

import data as D
import plan as P
from model import ModelConfig, WorldModel
import sigreg as SG
from sigreg import SIGReg
import train as TR


def timeit(fn, reps=3, warmup=1, sync=lambda: None):
    for _ in range(warmup):
        fn()
    sync()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def alternate(a, b, reps, sync=lambda: None):
    """Time fn a and fn b called alternately (b a, a b, ...), after one warm-up call each: the medians
    and the median of the per-pair ratios t_b / t_a, which the host's drift cancels from."""
    a(), b()
    ts = {a: [], b: []}
    for r in range(reps):
        for fn in ((a, b) if r % 2 else (b, a)):
            t0 = time.perf_counter()
            fn()
            sync()
            ts[fn].append(time.perf_counter() - t0)
    return float(np.median(ts[a])), float(np.median(ts[b])), float(np.median(np.array(ts[b]) / np.array(ts[a])))


def main():
    ap = argparse.ArgumentParser(description="Planning / training speed benchmark.")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--vocab", default="256,512,1024,2048,4096,8192", help="candidate counts to time")
    ap.add_argument("--dense-max", type=int, default=256, help="largest N timed for jepa-wm (it is slow)")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions (1 above 1024 candidates)")
    ap.add_argument("--dtype", default="auto", choices=("auto", "bf16", "fp32"),
                    help="planning precision, as plan.py (auto: bf16 where the hardware has it natively, else fp32)")
    ap.add_argument("--compile", action="store_true",
                    help="also time ad-e2e-jepa (every N) and jepa-wm (the first N) with a torch.compile'd "
                         "predictor (plan.py --compile), same run")
    ap.add_argument("--profile", action="store_true",
                    help="also print where an eager rollout's time goes (torch.profiler, ad-e2e-jepa, N = 256)")
    ap.add_argument("--against", metavar="MODEL_PY",
                    help="also time planning with another version of model.py (e.g. git show HEAD~1:model.py > "
                         "/tmp/model_old.py), the same weights, calls alternated with this one's: the paired ratio")
    ap.add_argument("--img", default="64x128", metavar="HxW",
                    help="frame size of the planning rows (default the toy's 64x128, an 8x16 patch grid; "
                         "128x256 gives 16x32: the speedup against the grid; the training rows keep 64x128)")
    ap.add_argument("--json", default="bench.json")
    args = ap.parse_args()
    malloc_kept = P.keep_freed_memory()          # as plan.py plans, before anything allocates (both models alike)
    if args.against and not os.path.isfile(args.against):
        raise SystemExit(f"error: --against {args.against}: no such file; write the other version first, "
                         f"e.g. git show HEAD~1:model.py > /tmp/model_old.py")
    try:
        img_h, img_w = (int(v) for v in args.img.lower().split("x"))
        ModelConfig(img_h=img_h, img_w=img_w)                      # its own checks: divisible by the patch, ...
    except ValueError as e:
        raise SystemExit(f"error: --img {args.img}: {e if 'divisible' in str(e) else 'give it as HxW, e.g. 128x256'}")

    def cfg(variant="ad-e2e-jepa"):                                # the planning rows' model config
        return ModelConfig(variant=variant, img_h=img_h, img_w=img_w)
    dev = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    sync = torch.cuda.synchronize if dev.startswith("cuda") else (lambda: None)
    torch.manual_seed(0)
    args.dtype = P.resolve_dtype(args.dtype, dev)
    res = {"device": dev, "threads": torch.get_num_threads(), "dtype": args.dtype, "native_bf16": P.native_bf16(dev),
           "img": [img_h, img_w], "grid": list(cfg().grid), "malloc_kept": malloc_kept}

    # --- the yardstick: dense matmul throughput --------------------------------------------
    for dt in (torch.float32, torch.bfloat16):
        a = torch.randn(2048, 2048, device=dev).to(dt)
        t = timeit(lambda: a @ a, reps=5, sync=sync)
        res[f"matmul_gflops_{str(dt)[6:]}"] = 2 * 2048 ** 3 / t / 1e9
    peak = res["matmul_gflops_float32"]
    print(f"device {dev} ({res['threads']} threads): matmul fp32 {peak:.0f} GFLOP/s, "
          f"bf16 {res['matmul_gflops_bfloat16']:.0f} GFLOP/s ({'native' if res['native_bf16'] else 'emulated'}); "
          f"planning in {args.dtype}, {img_h}x{img_w} frames (patch grid {res['grid'][0]}x{res['grid'][1]}); "
          f"malloc {'keeps freed memory' if res['malloc_kept'] else 'as the C library sets it'} (plan.keep_freed_memory)")

    # --- planning time per scene ---------------------------------------------------------------
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, size=(D.K + 2, img_h, img_w, 3), dtype=np.uint8)
    a_hist = rng.normal(size=(D.K, 3)) * [2.0, 0.1, 0.05]
    plan_rows = []

    def random_candidates(n):
        """n random action sequences (N, F, 3): cumulative steps of ~2 m forward, small lateral and yaw."""
        return np.cumsum(rng.normal(size=(n, D.F, 3)) * [2.0, 0.2, 0.05], axis=1)
    autocast_dev = "cuda" if dev.startswith("cuda") else "cpu"
    peak_plan = res["matmul_gflops_bfloat16"] if args.dtype == "bf16" else peak

    def planner(m, cand, plain=False):
        """One scene's planning with model m over candidates cand, as plan.py runs it."""
        def run():
            with torch.autocast(autocast_dev, dtype=torch.bfloat16, enabled=args.dtype == "bf16"):
                P.plan_costs(m, frames, a_hist, cand, batch=256, plain=plain)
        return run

    def time_plan(label, m, n, plain=False):
        """Median s/scene of planning n random candidates with m; appends a row and prints it."""
        cand = random_candidates(n)
        t = timeit(planner(m, cand, plain), reps=args.reps if n <= 1024 else 1, warmup=1 if n <= 2048 else 0,
                   sync=sync)
        # the FLOPs of the rollout that ran (chunks of 256 candidates, as plan_costs splits them)
        chunks = [min(256, n - i) for i in range(0, n, 256)]
        flops = sum(m.predictor_flops(batch=b, T=D.K + 1) * D.F if plain else m.plan_rollout_flops(b, D.F)
                    for b in chunks)
        plan_rows.append(dict(model=label, vocab=n, time_s=t, rollout_gflops=flops / t / 1e9,
                              mfu=flops / t / 1e9 / peak_plan))
        print(f"  plan {label:22s} N={n:5d}: {t:8.3f} s/scene  {flops / t / 1e9:7.1f} GFLOP/s "
              f"({100 * flops / t / 1e9 / peak_plan:4.1f} % of {args.dtype} matmul)")

    def paired_speedup(name, ms):
        """The two models (plan_rollout) timed alternately at the first N: the median paired ratio, which
        the host's drift over the minutes between the rows above cancels from."""
        cand = random_candidates(vocab[0])
        t_a, t_d, ratio = alternate(planner(ms["ad-e2e-jepa"], cand), planner(ms["jepa-wm"], cand), args.reps, sync)
        res.setdefault("paired_speedup_vs_jepa_wm", {"vocab": vocab[0]})[name] = dict(
            ad_e2e_jepa_s=t_a, jepa_wm_s=t_d, speedup=ratio)
        print(f"  {name}, both alternated {args.reps}x at N={vocab[0]}: ad-e2e-jepa {t_a:.3f} s/scene, "
              f"jepa-wm {t_d:.3f}; paired speedup {ratio:.1f}x")

    try:
        vocab = P.vocab_sizes(args.vocab)                # the same list plan.py --vocab takes
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    eager = {}
    for variant in ("ad-e2e-jepa", "jepa-wm"):
        m = WorldModel(cfg(variant)).to(dev).eval()
        for n in vocab:
            if variant == "jepa-wm" and n > args.dense_max:
                continue
            time_plan(variant, m, n)
        if variant != "jepa-wm" or vocab[0] <= args.dense_max:
            time_plan(f"{variant} (plain rollout)", m, vocab[0], plain=True)
            eager[variant] = m
    if "jepa-wm" in eager:
        paired_speedup("eager", eager)
    # --- where the eager rollout's time goes: self time per aten op, the top ones --------------
    if args.profile:
        from torch.profiler import ProfilerActivity, profile
        m = WorldModel(cfg()).to(dev).eval()
        cand = random_candidates(256)
        run = planner(m, cand)
        run()                                                                 # warm-up
        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.startswith("cuda") else [])
        with profile(activities=acts) as prof:
            for _ in range(3):
                run()
            sync()
        ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
        total = sum(e.self_cpu_time_total for e in ops)
        res["profile_self_cpu_share"] = {e.key: e.self_cpu_time_total / total for e in ops[:10]}
        print("  eager rollout, share of self CPU time: " +
              ", ".join(f"{k} {100 * v:.1f} %" for k, v in res["profile_self_cpu_share"].items()))

    # --- A/B: this model.py against another version of it, in one process ---------------------
    # Separate runs on a shared host drift by +-25 % within minutes; calls alternated one by one with
    # the same weights and inputs give a ratio that drift cancels from (the median of per-pair ratios).
    if args.against:
        import importlib.util
        spec = importlib.util.spec_from_file_location("model_against", args.against)
        other = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(other)
        this_m = WorldModel(cfg()).to(dev).eval()
        that_m = other.WorldModel(other.ModelConfig(img_h=img_h, img_w=img_w)).to(dev).eval()
        try:
            that_m.load_state_dict(this_m.state_dict())
        except RuntimeError as e:
            raise SystemExit(f"error: --against {args.against}: its WorldModel has other parameters than this "
                             f"model.py's, so the two cannot run the same weights ({str(e).splitlines()[0]})")
        cand = random_candidates(vocab[0])
        res["against"] = {"model_py": args.against}
        for plain in (False, True):
            with torch.autocast(autocast_dev, dtype=torch.bfloat16, enabled=args.dtype == "bf16"):
                same = np.array_equal(P.plan_costs(this_m, frames, a_hist, cand, batch=256, plain=plain),
                                      P.plan_costs(that_m, frames, a_hist, cand, batch=256, plain=plain))
            t_this, t_that, ratio = alternate(planner(this_m, cand, plain), planner(that_m, cand, plain), 2 * args.reps, sync)
            name = "plain rollout" if plain else "plan_rollout"
            res["against"][name] = dict(this_s=t_this, against_s=t_that, speedup=ratio, same_costs=same)
            print(f"  {name}, N={vocab[0]}, alternated {2 * args.reps}x: this model.py {t_this:.3f} s/scene, "
                  f"{args.against} {t_that:.3f}; paired speedup {ratio:.3f}x; costs bit-equal: {same}")

    # --- the same planner with a compiled predictor (plan.py --compile) ------------------------
    # As plan.py --compile does it: the first call compiles for its batch shape (chunks of 256).
    # The dense jepa-wm is compiled too, at the first N: what fusion saves depends on the model and
    # the host (AMX, bf16: ours 1.4-1.5x, its rollout bound by elementwise memory traffic; AVX2, fp32:
    # ours 1.00x, the dense one 1.44x; README Speed), so "both compiled" is a speedup of its own.
    # The compiled pair is also timed alternately at the first N, as the eager pair above.
    if args.compile:
        res["compile_s"], compiled = {}, {}
        for variant in ("ad-e2e-jepa", "jepa-wm"):
            if variant == "jepa-wm" and vocab[0] > args.dense_max:
                continue
            m = WorldModel(cfg(variant)).to(dev).eval()
            m.predictor = torch.compile(m.predictor)
            t0 = time.perf_counter()
            planner(m, np.zeros((vocab[0], D.F, 3)))(); sync()
            res["compile_s"][variant] = time.perf_counter() - t0   # the one-off compile (+ one scene)
            print(f"  compile of {variant}'s predictor (first scene included): {res['compile_s'][variant]:.1f} s")
            for n in (vocab if variant == "ad-e2e-jepa" else vocab[:1]):
                time_plan(f"{variant} (compiled)", m, n)
            compiled[variant] = m
        if "jepa-wm" in compiled:
            paired_speedup("compiled", compiled)
    res["plan"] = plan_rows
    times = lambda label: {r["vocab"]: r["time_s"] for r in plan_rows if r["model"] == label}   # N -> s / scene
    t_ad, t_dense = times("ad-e2e-jepa"), times("jepa-wm")
    t_comp, t_dense_comp = times("ad-e2e-jepa (compiled)"), times("jepa-wm (compiled)")
    t_plain = {r["model"][:-len(" (plain rollout)")]: r["time_s"] for r in plan_rows if r["model"].endswith("(plain rollout)")}
    t_first = {r["model"]: r["time_s"] for r in plan_rows if r["vocab"] == vocab[0]}
    res["plan_rollout_speedup"] = {v: t_plain[v] / t_first[v] for v in t_plain}
    if "jepa-wm" in t_plain:
        res["speedup_vs_jepa_wm_plain"] = t_plain["jepa-wm"] / t_plain["ad-e2e-jepa"]
    if t_comp:
        res["compile_speedup"] = {n: t_ad[n] / t_comp[n] for n in t_comp if n in t_ad}
    if t_dense_comp:
        res["compile_speedup_jepa_wm"] = {n: t_dense[n] / t_dense_comp[n] for n in t_dense_comp if n in t_dense}
        res["speedup_vs_jepa_wm_compiled"] = {n: t_dense_comp[n] / t_comp[n] for n in t_dense_comp if n in t_comp}
    res["speedup_vs_jepa_wm"] = {n: t_dense[n] / t_ad[n] for n in t_dense if n in t_ad}
    ns = sorted(t_ad)
    res["time_growth_per_doubling"] = [t_ad[b] / t_ad[a] for a, b in zip(ns, ns[1:])]

    # --- a training step (single-step loss) at `python train.py`'s batch (64) and at the batch of
    # `train.py --rollout`'s warm start (16), which is most of the default recipe's steps
    m = WorldModel(ModelConfig()).to(dev)
    sig = SIGReg(num_directions=256).to(dev)
    cfg = dict(rollout=False, sigreg_weight=0.09)
    opt = TR.adamw([p for p in m.parameters() if p.requires_grad], 1e-4, 0.05)   # train.py's optimizer
    for key, B in (("train", TR.DEFAULT_BATCH), ("train_warm", TR.DEFAULT_WARM_BATCH)):
        x = torch.randn(B, D.K + 2, 8, 16, 128, device=dev)
        act = torch.randn(B, D.K + 1, 3, device=dev)

        def step():
            loss, _ = TR.compute_loss(m, {"x": x, "a": act}, cfg, sig, torch.Generator(device=dev).manual_seed(0))
            opt.zero_grad()
            loss.backward()
            opt.step()
        t = timeit(step, reps=args.reps if B >= 64 else 4 * args.reps, sync=sync)   # the small step: more reps
        flops = 3 * m.predictor_flops(batch=B, T=D.K + 1)          # forward + backward ~ 3x forward
        res[key] = dict(batch=B, step_s=t, samples_per_s=B / t, predictor_gflops=flops / t / 1e9,
                        mfu_fp32=flops / t / 1e9 / peak)
        print(f"  train step (batch {B}, single-step): {t * 1e3:.0f} ms, {B / t:.0f} samples/s, predictor "
              f"{flops / t / 1e9:.1f} GFLOP/s ({100 * flops / t / 1e9 / peak:.1f} % of fp32 matmul)")
    # --- the AdamW update alone (the model's gradients from the last step): train.py's foreach=True,
    # a few multi-tensor ops per parameter group, against the per-tensor loop that is torch's default
    # on a CPU (bit-equal weights; the default on CUDA is foreach already)
    def adamw(foreach):
        o = torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-4, foreach=foreach)
        return o.step
    t_fe, t_loop, ratio = alternate(adamw(True), adamw(False), 8 * args.reps, sync)
    res["adamw_step"] = dict(params=sum(p.numel() for p in m.parameters() if p.requires_grad),
                             foreach_s=t_fe, per_tensor_s=t_loop, speedup=ratio)
    print(f"  AdamW update ({res['adamw_step']['params'] / 1e6:.2f}M parameters): {t_fe * 1e3:.2f} ms foreach, "
          f"{t_loop * 1e3:.2f} ms per tensor (paired speedup {ratio:.2f}x)")
    B = TR.DEFAULT_BATCH
    # --- SIGReg's trig sums (sigreg._TrigSums), forward + backward at the single-step default's shape:
    # L = (K+2) * 8 patch locations = 40 groups of B = 64 samples on M = 256 directions, in the chunks
    # of groups that stay in a CPU's cache (sigreg.group_chunk) against the whole tensor at once.
    xs = torch.randn((D.K + 2) * 8, B, 256, device=dev, requires_grad=True)
    up, tk = torch.randn(2, xs.shape[0], 256, len(sig.t), device=dev), sig.t.to(dev)

    def trig_sums(rows):
        def run():
            xs.grad = None
            (SG._TrigSums.apply(xs, tk, rows, sig.t0_is_zero) * up).sum().backward()
        return run
    rows = SG.group_chunk(xs)
    t_ch, t_whole, ratio = alternate(trig_sums(rows), trig_sums(xs.shape[0]), 2 * args.reps, sync)
    res["sigreg_trig_sums"] = dict(shape=list(xs.shape), rows=rows, chunked_s=t_ch, whole_s=t_whole, speedup=ratio)
    print(f"  SIGReg trig sums {tuple(xs.shape)}, forward + backward: {t_ch * 1e3:.1f} ms in chunks of {rows} groups, "
          f"{t_whole * 1e3:.1f} ms whole (paired speedup {ratio:.2f}x)")
    # --- the ranking term's wrong futures (train.py --rank-weight): forward + backward of their rollout,
    # B = train.py --rollout's batch (16) x M = 3 (the defaults), each sample's context shared by its
    # M rows (shared_context, as ranking_loss runs it) against one copy of the context per row.
    Bs, M = TR.DEFAULT_ROLLOUT_BATCH, 3
    zc = torch.randn(Bs, D.K + 1, *m.cfg.latent_grid, m.cfg.latent_dim, device=dev, requires_grad=True)
    ac, neg = torch.randn(Bs, D.K, 3, device=dev), torch.randn(Bs * M, D.F, 3, device=dev)

    def negatives(shared):
        def run():
            if shared:
                z = m.rollout(zc, ac, neg, tbptt=True, shared_context=True)
            else:
                z = m.rollout(zc.repeat_interleave(M, 0), ac.repeat_interleave(M, 0), neg, tbptt=True)
            z.square().mean().backward()
        return run
    t_sh, t_rows, ratio = alternate(negatives(True), negatives(False), args.reps, sync)
    res["rank_negatives"] = dict(batch=Bs, negatives=M, shared_s=t_sh, per_row_s=t_rows, speedup=ratio)
    print(f"  ranking term's wrong futures ({Bs} x {M}), rollout forward + backward: {t_sh * 1e3:.0f} ms with the "
          f"shared context, {t_rows * 1e3:.0f} ms with one per row (paired speedup {ratio:.2f}x)")
    # --- a whole rollout-phase step (batch Bs, forward + backward of compute_loss, no optimizer step):
    # plain (the paper's loss, --rank-weight 0), with the ranking term at every horizon
    # (--no-rank-final), and at the last one alone (--rollout's default, --rank-final, whose wrong
    # futures run their first F-1 calls without autograd). Each is alternated with the plain step:
    # the paired ratios are what the term costs.
    xr = torch.randn(Bs, D.K + 1 + D.F, 8, 16, 128, device=dev)
    ar = torch.randn(Bs, D.K + D.F, 3, device=dev)
    rcfg = dict(rollout=True, sigreg_weight=0.09, rank_negatives=M, rank_temp=0.1)

    def rollout_step(**rank):
        def run():
            loss, _ = TR.compute_loss(m, {"x": xr, "a": ar}, dict(rcfg, **rank), sig,
                                      torch.Generator(device=dev).manual_seed(0))
            m.zero_grad(set_to_none=True)
            loss.backward()
        return run
    plain = rollout_step(rank_weight=0.0)
    t_p, t_full, r_full = alternate(plain, rollout_step(rank_weight=0.3), args.reps, sync)
    t_p2, t_fin, r_fin = alternate(plain, rollout_step(rank_weight=0.3, rank_final=True), args.reps, sync)
    res["rollout_step"] = dict(batch=Bs, plain_s=(t_p + t_p2) / 2, rank_s=t_full, rank_final_s=t_fin,
                               rank_ratio=r_full, rank_final_ratio=r_fin)
    print(f"  rollout-phase step (batch {Bs}), forward + backward: plain (--rank-weight 0) {(t_p + t_p2) / 2 * 1e3:.0f} "
          f"ms, + the ranking term at every horizon (--no-rank-final) {t_full * 1e3:.0f} ms ({r_full:.2f}x), at the "
          f"last alone (the default) {t_fin * 1e3:.0f} ms ({r_fin:.2f}x)")
    res["peak_memory_mb"] = (torch.cuda.max_memory_allocated() / 2 ** 20 if dev.startswith("cuda")
                             else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    print(f"speedup over jepa-wm: " + ", ".join(f"N={n}: {s:.1f}x" for n, s in res["speedup_vs_jepa_wm"].items())
          + (f" (both with model.rollout: {res['speedup_vs_jepa_wm_plain']:.1f}x)" if "jepa-wm" in t_plain else ""))
    print(f"plan_rollout vs rollout at N={vocab[0]}: " + ", ".join(f"{v} {s:.2f}x" for v, s in res["plan_rollout_speedup"].items()))
    if t_comp:
        print(f"compiled vs eager: " + ", ".join(f"N={n}: {s:.2f}x" for n, s in res["compile_speedup"].items()))
    if t_dense_comp:
        print(f"jepa-wm compiled vs eager: " + ", ".join(f"N={n}: {s:.2f}x" for n, s in res["compile_speedup_jepa_wm"].items())
              + "; speedup over jepa-wm, both compiled: "
              + ", ".join(f"N={n}: {s:.1f}x" for n, s in res["speedup_vs_jepa_wm_compiled"].items()))
    print(f"time growth per doubling of N: " + ", ".join(f"{g:.2f}" for g in res["time_growth_per_doubling"]))
    print(f"peak memory {res['peak_memory_mb']:.0f} MB")
    with open(args.json + ".tmp", "w") as fh:
        json.dump(res, fh, indent=1)
    os.replace(args.json + ".tmp", args.json)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
