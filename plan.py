"""
plan.py -- zero-shot goal-conditioned planning with a trained world model (Sec. 3.3, Table 1).

  python plan.py --vocab 256                 # latest checkpoint under out/, test split
  python plan.py --ckpt out/ad-e2e-jepa-rollout/ckpt.pt --vocab 1024 --viz 4
  python plan.py --vocab 256,512,1024,2048,4096,8192 --scenes 50   # the candidate sweep, in one pass
  python plan.py --ckpt out/s0/ckpt.pt,out/s1/ckpt.pt,out/s2/ckpt.pt  # an ensemble of three runs

For every test scene, with no driving policy at all:
  1. encode the K+1 context frames and the goal frame I_{t+F} into latents z;
  2. take N candidates from the trajectory vocabulary (sorted by angle, evenly subsampled)
     and turn each candidate's poses into actions (Eq. 3);
  3. roll the world model out F steps for all candidates in one batch (sliding K+1 window;
     model.plan_rollout: the frames all candidates share run once, and only the last frame's
     output is computed -- the same numbers as model.rollout up to float rounding, ~1.4x faster);
  4. cost C^i = || z_{t+F} - zhat^i_{t+F} ||^2 (Eq. 13); pick the argmin (Eq. 14).
Then score the pick with metrics.py (EPDMS and sub-metrics), the final-pose errors, the hit
rate of the ground truth among the candidates (Eqs. 27-28) and the planning time. Reference rows
place the model: a perfect world model (the toy renders the true view at each candidate's final
pose: the upper bound of ANY world model in this latent space), the pose oracle (the best the
vocabulary allows), constant velocity and a random candidate. Two diagnostics say why a model
plans as it does: the rank correlation of its costs with the perfect model's (printed with the
perfect row), and `--distance-sweep N` (does it know how far a candidate goes?).
"""
import argparse
import ctypes
import glob
import json
import os
import sys
import time

import numpy as np
import torch

import data as D
import metrics as M
from model import WorldModel

K, F = D.K, D.F


def native_bf16(device):
    """Whether `device` multiplies bf16 matrices in hardware: a CUDA GPU that supports bf16, or a
    CPU with AMX or AVX512-BF16 (Intel Cooper Lake / Sapphire Rapids on; torch.cpu.get_capabilities).
    Elsewhere bf16 matmuls are emulated in fp32 registers, with a conversion on every load and
    store, and run slower than fp32 itself: plan.py's --dtype auto then plans in fp32."""
    if device.startswith("cuda"):
        return torch.cuda.is_bf16_supported()
    if device == "cpu":
        caps = torch.cpu.get_capabilities()
        return bool(caps.get("amx_bf16") or caps.get("avx512_bf16"))
    return False


def resolve_dtype(dtype, device):
    """--dtype auto -> "bf16" where native_bf16(device), else "fp32"; "bf16" / "fp32" as given."""
    return ("bf16" if native_bf16(device) else "fp32") if dtype == "auto" else dtype


def keep_freed_memory():
    """Make glibc's malloc keep the memory a rollout frees for the next one, instead of handing it
    back to the kernel and page-faulting it in again. Returns whether the allocator took the
    settings (False where the C library is not glibc: macOS, Windows, musl; nothing changes there).

    A scene's rollout allocates and frees activations of a few MB hundreds of times. By default
    glibc (mallopt(3)) serves blocks above a moving threshold (128 KB at start, raised to the size
    of each mapped block freed, at most 32 MB) with mmap and unmaps them on free, and gives the
    free top of its heap back to the kernel once it exceeds twice that threshold; memory given
    back is page-faulted in again, zeroed, by the next call that touches it. On the AMD host some
    planning processes ran at ~120-150k page faults a scene, others at a tenth of that, from one
    run of the same command to the next; `python plan.py --vocab 256` took 14:11 and 14:15 (1.15-
    1.17 s a scene, 78-88 M faults) without this call and 12:21 (0.96 s, 5.6 M) with it (README,
    Planning). The fixed settings keep freed memory in the heap: blocks up to 32 MB (glibc's
    largest threshold) come from it, its free top is kept up to 1 GB, and it grows 64 MB at a
    time. The costs are the same bits (only where the memory comes from changes). Training's
    step times were the same with and without it (its activations live until the backward pass),
    so train.py does not call it. The peak memory is about the same (max RSS 1.29 against 1.26 GB
    on the test split), held until the process exits."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError, TypeError):  # no mallopt in this C library
        return False
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3              # glibc's <malloc.h>
    settings = ((M_MMAP_THRESHOLD, 32 << 20), (M_TRIM_THRESHOLD, 1 << 30), (M_TOP_PAD, 64 << 20))
    return all([mallopt(k, v) == 1 for k, v in settings])                    # 1: taken (musl's stub: 0)


def find_latest_ckpt(out="out"):
    cands = glob.glob(os.path.join(out, "*", "ckpt.pt"))
    if not cands:
        raise FileNotFoundError(f"no checkpoint under {out}/: train one with `python train.py --rollout` "
                                f"or pass --ckpt PATH")
    return max(cands, key=os.path.getmtime)


def load_model(path, device):
    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint {path} does not exist: train one with `python train.py` or fix --ckpt")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = WorldModel.from_checkpoint(ckpt).to(device).eval()
    return model, ckpt


def candidate_actions(poses):
    """(N, F, 3) candidate poses P_{t+1..t+F} in the current frame -> (N, F, 3) actions
    a_t..a_{t+F-1}: prepend P_t = 0 and take Relative of consecutive poses (Eq. 3)."""
    full = np.concatenate([np.zeros((len(poses), 1, 3)), poses], axis=1)   # (N, F+1, 3)
    return D.actions_from_poses(full)


def evenly_spaced(items, n):
    """At most n evenly spaced elements of items (all of them when n <= 0 or n >= len)."""
    items = np.asarray(items)
    if n <= 0 or n >= len(items):
        return items
    return items[np.unique(np.linspace(0, len(items) - 1, n).astype(int))]


SCENE = list(range(K + 1)) + [K + F]   # a window's frames the planner sees: t-K..t, then the goal t+F


def model_label(variant, ckpt):
    """The table's name of a checkpoint's model: "<variant> + rollout" once a --rollout run has
    trained in its rollout phase. A checkpoint that run saved during its warm start (its last
    logged step in phase "warm") is still the single-step model, and is named as one."""
    history = ckpt.get("history") or [{}]
    rolled = ckpt["config"]["rollout"] and history[-1].get("phase", "main") != "warm"
    return variant + (" + rollout" if rolled else "")


def scene_frames(ds, i):
    """(K+2, H, W, 3): scene i's K+1 context frames, then its goal frame I_{t+F}."""
    return ds.frames[ds.win[i, SCENE]]


# Candidates per rollout call: the 256 candidates and the ground truth (the hit rate's) in one call;
# a second call for the one left over cost ~8 % of a scene on 2 CPU cores (README Speed).
BATCH = 512


def check_context(context):
    """--context C: the planner's windows hold the last C of the K+1 context frames (1..K+1)."""
    if not isinstance(context, (int, np.integer)) or not 1 <= context <= K + 1:
        raise ValueError(f"--context {context}: the planner sees 1 to K+1 = {K + 1} context frames "
                         f"(default {K + 1}, the paper's)")


@torch.no_grad()
def plan_costs(model, frames, a_hist, cand_poses, batch=BATCH, plain=False, whiten=None, context=K + 1):
    """Eq. 13 for every candidate of one scene.
    frames: (K+2, H, W, 3) uint8 -- the K+1 context frames then the goal frame I_{t+F}
    a_hist: (K, 3) logged actions a_{t-K..t-1}; cand_poses: (N, F, 3). Returns costs (N,).
    context (--context C, not in the paper): roll out from the last C context frames z_{t-C+1..t}
    (and their C-1 actions) with C-frame windows instead of the paper's K+1: the frame-causal
    predictor was trained to predict from every prefix of its window (Eq. 18's L[0] covers them
    all), so a shorter window is in its training distribution; it costs fewer tokens per call.
    plain: roll out with model.rollout (no shared-frame cache, every frame's output), the planner
    before plan_rollout existed: bit-identical to its numbers, ~1.4x slower.
    whiten: None for Eq. 13, or A (D, D) from error_whitening: the cost is then || (zhat - z) A ||^2,
    the Mahalanobis distance under the learned model's own error covariance (--cost mahalanobis)."""
    check_context(context)
    dev = model.action_mean.device
    x = torch.from_numpy(frames[K + 1 - context:]).to(dev).permute(0, 3, 1, 2)[None]   # (1, C+1, 3, H, W)
    z = model.embed(x)                                                      # (1, C+1, h, w, d)
    z_ctx, z_goal = z[:, :context], z[:, context]                            # (1, C, ...), (1, h, w, d)
    a_ctx = torch.from_numpy(a_hist[K + 1 - context:]).float().to(dev)[None]  # (1, C-1, 3): a_{t-C+1..t-1}
    acts = torch.from_numpy(candidate_actions(cand_poses)).float().to(dev)  # (N, F, 3)
    costs = []
    for i in range(0, len(acts), batch):
        z_hat = (model.rollout if plain else model.plan_rollout)(z_ctx, a_ctx, acts[i:i + batch])  # (n, F, h, w, d)
        diff = (z_hat[:, -1] - z_goal).flatten(1)                            # (n, D): zhat^i_{t+F} - z_{t+F}
        if whiten is not None:                                               # in fp32 also under bf16 autocast
            with torch.autocast(dev.type, enabled=False):
                diff = diff.float() @ whiten.to(dev)                         # (n, D) whitened residuals
        costs.append(diff.pow(2).sum(1))                                     # Eq. 13 (in whitened coordinates)
    return torch.cat(costs).float().cpu().numpy()


@torch.no_grad()
def perfect_costs(model, ds, i, cand_poses, batch=256, views=None):
    """The same cost with the TRUE future: render the camera at each candidate's final pose at
    time t+F (other agents and lights as logged), embed it, compare with the goal latent.
    views: the (N, H, W, 3) rendered views, when already rendered (an ensemble renders them once)."""
    dev = model.action_mean.device
    views = ds.render(i, cand_poses[:, -1], F) if views is None else views   # (N, H, W, 3)
    goal = ds.frames[ds.win[i, K + F]][None]                                  # (1, H, W, 3)
    # the goal frame is embedded in the same call as every chunk of views: a matmul may round an
    # image differently in batches of different sizes (on some CPUs), and then a view that IS the
    # goal frame (the true path's) would cost ~1e-14 instead of exactly 0
    costs, step = [], max(1, batch - 1)                                        # views per call, beside the goal
    for j in range(0, len(views), step):
        frames = np.concatenate([goal, views[j:j + step]])                    # (1+n, H, W, 3)
        z = model.embed(torch.from_numpy(frames).to(dev).permute(0, 3, 1, 2)[:, None])[:, 0]
        costs.append((z[1:] - z[:1]).flatten(1).float().pow(2).sum(1))       # (n,) ||z_view - z_goal||^2
    return torch.cat(costs).cpu().numpy()


# --- The cost's metric: --cost mahalanobis (not in the paper) -----------------------------
# Eq. 13 weighs every direction of the latent alike, as if the learned model's prediction of
# z_{t+F} were off by isotropic noise. It is not. Rolled out under the logged actions of training
# windows, the default model's 8-step error e = z_{t+F} - zhat_{t+F} (D = 2*4*32 = 256 numbers)
# has a covariance Sigma whose eigenvalues run from 8.8 down to 0.02 (trace 185): most of its
# error lies in a few directions, and along those, even the right candidate's prediction is far
# from the goal. If e ~ N(0, Sigma), the candidate most likely to end at the goal minimizes
#     C^i = (z_{t+F} - zhat^i_{t+F})^T Sigma^-1 (z_{t+F} - zhat^i_{t+F}),
# the Mahalanobis distance: Eq. 13 in coordinates where the model's errors are white, and Eq. 13
# itself when Sigma = sigma^2 I. Sigma is estimated from n windows and shrunk halfway to its
# diagonal, Sigma_s = (1 - s) Sigma + s diag(Sigma), s = 1/2: the smallest eigenvalues of a sample
# covariance are biased low, and Sigma^-1 would amplify exactly those directions (s was chosen on
# the validation split, README Planning). It costs the model nothing to learn: one pass over n
# training windows before planning.
def whitening_from_errors(errors, shrink=0.5):
    """errors (n, D) -> A (D, D), symmetric, with A A = Sigma_s^-1 (so ||e A||^2 = e Sigma_s^-1 e^T).
    Sigma_s = (1 - shrink) * cov(errors) + shrink * diag(cov(errors)); shrink = 1 whitens each
    coordinate alone, shrink = 0 uses the sample covariance as it is."""
    if not 0.0 <= shrink <= 1.0:
        raise ValueError(f"shrink={shrink}: the shrinkage toward the diagonal must lie in [0, 1]")
    e = errors.double()
    if e.dim() != 2 or len(e) < 2:
        raise ValueError(f"need errors of shape (n >= 2, D), got {tuple(e.shape)}")
    S = torch.cov(e.T)                                                    # (D, D)
    S = (1 - shrink) * S + shrink * torch.diag(torch.diag(S))              # Sigma_s
    lam, V = torch.linalg.eigh(S)                                         # Sigma_s = V diag(lam) V^T
    if lam.min() <= 0:
        raise ValueError(f"the error covariance is singular (smallest eigenvalue {lam.min().item():.3g}) with "
                         f"{len(e)} windows for a {e.shape[1]}-number latent: use more windows (--cost-windows) "
                         f"or more shrinkage")
    return ((V * lam.rsqrt()) @ V.T).float()                              # Sigma_s^(-1/2)


MAX_WHITEN_DIM = 4096   # a full covariance of the dense variants' 16,384-number latents would need 1 GB and far more windows


@torch.no_grad()
def error_whitening(model, ds, n=2048, shrink=0.5, batch=64, context=K + 1):
    """The learned model's F-step errors under logged actions on n evenly spaced windows of ds (the
    training split), the way plan_costs rolls out (from `context` frames), turned into the whitening
    A of whitening_from_errors."""
    if n < 2 or not 0 <= shrink <= 1:   # checked before the pass over the windows, not after it
        raise ValueError(f"--cost-windows {n} --cost-shrink {shrink}: the covariance needs at least 2 windows and "
                         f"a shrinkage in [0, 1] (defaults 2048 and 0.5)")
    dev = model.action_mean.device
    D_lat = int(np.prod(model.cfg.latent_grid)) * model.cfg.latent_dim
    if D_lat > MAX_WHITEN_DIM:
        raise ValueError(f"--cost mahalanobis: {model.cfg.variant}'s latent has {D_lat} numbers per frame, more than "
                         f"{MAX_WHITEN_DIM} for which a full error covariance is estimated here; use --cost l2")
    idx = evenly_spaced(np.arange(len(ds)), n)
    errors = []
    c0 = K + 1 - context                                                  # the first context frame used
    for c in range(0, len(idx), batch):
        ii = idx[c:c + batch]
        fr = ds.read_frames(ds.win[ii][:, SCENE[c0:]].reshape(-1))        # (b*(C+1), H, W, 3): the last C + goal
        x = torch.from_numpy(fr).to(dev).view(len(ii), context + 1, *fr.shape[1:]).permute(0, 1, 4, 2, 3)  # (b, C+1, 3, H, W)
        z = model.embed(x)                                                # (b, C+1, h, w, d)
        a = torch.from_numpy(ds.actions[ii]).float().to(dev)              # (b, K+F, 3): a_{t-K..t+F-1}
        z_hat = model.rollout(z[:, :context], a[:, c0:K], a[:, K:])        # (b, F, h, w, d), the logged future
        errors.append((z[:, context] - z_hat[:, -1]).flatten(1).cpu())    # (b, D): e = z_{t+F} - zhat_{t+F}
    return whitening_from_errors(torch.cat(errors), shrink)


def distance_sweep(model, ds, scenes, autocast, scales=np.linspace(0.5, 1.5, 11), whiten=None, context=K + 1):
    """Does the model know how FAR a candidate goes? For each scene, the candidates are the
    ground-truth path with every position scaled by s (headings kept): s = 1 is the truth, s = 0.8
    stops 20 % short. Returns the learned and the perfect world model's costs, each normalized by
    its maximum over s and averaged over scenes, and the argmin s per scene. A model whose learned
    curve is flat where the perfect one has a sharp minimum at s = 1 cannot plan the distance.
    Chance: a cost blind to the distance picks each s alike, mean |argmin s - 1| = mean_s |s - 1|
    (3/11 = 0.27 for the default 0.5 ... 1.5); the perfect model scores 0."""
    learned, perfect, best = [], [], []
    for i in scenes:
        gt = ds.poses[i, K + 1:]                                              # (F, 3)
        cand = np.stack([np.concatenate([gt[:, :2] * s, gt[:, 2:]], 1) for s in scales])   # (S, F, 3)
        with autocast:
            lc = plan_costs(model, scene_frames(ds, i), ds.actions[i, :K], cand, whiten=whiten, context=context)
            pc = perfect_costs(model, ds, i, cand)
        learned.append(lc / lc.max()); perfect.append(pc / pc.max())
        best.append((scales[lc.argmin()], scales[pc.argmin()]))
    best = np.array(best)
    return dict(scales=scales.tolist(), learned=np.mean(learned, 0).tolist(), perfect=np.mean(perfect, 0).tolist(),
                argmin_err_learned=float(np.abs(best[:, 0] - 1).mean()), argmin_err_perfect=float(np.abs(best[:, 1] - 1).mean()),
                argmin_err_chance=float(np.abs(scales - 1).mean()), scenes=len(scenes))


def rank_corr(a, b):
    """Spearman's rank correlation of two cost vectors (ties broken by order)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


# --- An ensemble of world models: --ckpt A,B,C (not in the paper) -------------------------
# Two training runs of the same recipe (seeds 0, 1, 2) pick the same candidate in only about a
# fifth of the test scenes, although each plans about as well as the others: much of a learned
# model's error is the variance of its training run, not a bias of the recipe (README Planning,
# "Where the remaining error lies"). Planning with several runs at once averages that variance
# out. Their costs have different scales (each model's latent space is its own, and so is each
# one's --cost mahalanobis covariance), so each is standardized over the scene's N candidates
# before they are summed:
#     C^i = sum_m (C_m^i - mean_j C_m^j) / std_j C_m^j,     j = 1..N,
# the ground truth's cost (the hit rate's) standardized alike. It costs M times the planning
# (and the training) of one model.
def ensemble_costs(costs):
    """(M, N+1) costs of one scene's N candidates and the ground truth (last) under M models ->
    (N+1,) combined costs. One model's costs are returned as they are, so a single checkpoint
    plans exactly as without this function. A model that gives every candidate the same cost
    (std 0) tells the candidates nothing apart and adds 0."""
    costs = np.asarray(costs)
    if len(costs) == 1:
        return costs[0]
    c = costs.astype(np.float64)
    mu, sd = c[:, :-1].mean(1, keepdims=True), c[:, :-1].std(1, keepdims=True)   # (M, 1) over the N candidates
    return np.divide(c - mu, sd, out=np.zeros_like(c), where=sd > 0).sum(0)      # (N+1,)


def table(rows, title):
    """Print rows in the layout of the paper's Table 1 and Table 4."""
    print(f"\n{title}")
    print(f"{'method':28s} {'EPDMS':>6s} {'EPDMS+':>6s} {'time s':>7s} {'FDE':>5s} {'dx':>5s} {'dy':>5s} "
          f"{'dth':>5s} {'hit1/5 %':>11s}")
    for name, r in rows:
        hit = f"{r['hit1']:.1f}/{r['hit5']:.1f}" if r.get("hit1") is not None else "-"
        tm = f"{r['time_s']:.3f}" if r.get("time_s") is not None else "-"
        print(f"{name:28s} {r['epdms']:6.1f} {r['epdms_dagger']:6.1f} {tm:>7s} {r['fde']:5.2f} {r['dx']:5.2f} "
              f"{r['dy']:5.2f} {r['dtheta_deg']:5.1f} {hit:>11s}")
    print(f"\n{'method (Table 4 layout)':28s} " + " ".join(f"{k.upper():>5s}" for k in M.KEYS) + "  EPDMS")
    for name, r in rows:
        print(f"{name:28s} " + " ".join(f"{r[k]:5.1f}" if r.get(k) is not None else "    -" for k in M.KEYS)
              + f" {r['epdms']:6.1f}")


def summarize(ds, scenes, picks, gt_rank=None, times=None, built=None, per_scene=None):
    """Score picked plans {scene: (8, 3)} with metrics.py; EC against the previous scene's pick.
    built: a dict of ScoringScenes to reuse across calls (plan.py scores the learned model and
    every reference row on the same scenes: the scenes, their lane arrays and the logged
    expert's scores for the human filter are then built once instead of once per row).
    per_scene: a dict that receives each scene's EPDMS (%) and FDE (m), in the order of scenes
    (for standard errors and paired comparisons of two runs on the same scenes: report.py)."""
    per = []
    built = {} if built is None else built

    def scene(j):
        if j not in built:
            built[j] = ds.scoring_scene(j)
        return built[j]
    for i in scenes:
        # each scene is built once (also as its successor's EC neighbour), so metrics.py's
        # per-scene cache (lane segments, the expert's scores) is reused
        sc = scene(i)
        p = ds.prev[i]
        prev = (picks[p], scene(p)) if p in picks else (None, None)
        per.append(M.score_scene(picks[i], sc, prev_plan=prev[0], prev_scene=prev[1]))
    out = M.aggregate(per)
    err = M.displacement_errors(np.stack([picks[i] for i in scenes]), ds.poses[scenes, K + 1:])
    out.update({k: float(np.mean(v)) for k, v in err.items()})
    out["goal_dist"] = float(np.linalg.norm(ds.poses[scenes, -1, :2], axis=1).mean())
    if gt_rank is not None:
        r = np.array([gt_rank[i] for i in scenes])
        out["hit1"], out["hit5"] = float((r < 1).mean() * 100), float((r < 5).mean() * 100)
    out["time_s"] = float(np.median(times)) if times else None
    out["scenes"] = len(scenes)
    if per_scene is not None:
        per_scene["epdms"] = [100.0 * r["epdms"] for r in per]
        per_scene["fde"] = [M.displacement_errors(picks[i], ds.poses[i, K + 1:])["fde"] for i in scenes]
    return out


def viz(ds, i, cand, costs, pick, path):
    """Figure-4 style picture: context frame, goal frame, BEV with candidates coloured by cost
    (blue = low, red = high), the selection (green) and the ground truth (red, drawn by draw_bev)."""
    from PIL import Image
    H, W = ds.frames.shape[1:3]
    order = np.argsort(-costs)                        # draw the best last, on top
    r = (np.argsort(np.argsort(costs)) / max(len(costs) - 1, 1))[order]
    cols = [(int(255 * v), 60, int(255 * (1 - v))) for v in r]
    bev = D.draw_bev(ds, i, size=2 * H * 2, trajs=list(cand[order]) + [pick], colors=cols + [(0, 230, 0)])
    im = Image.new("RGB", (2 * W + bev.size[0], bev.size[1]), "white")
    im.paste(Image.fromarray(ds.frames[ds.win[i, K]]).resize((2 * W, 2 * H)), (0, 0))
    im.paste(Image.fromarray(ds.frames[ds.win[i, K + F]]).resize((2 * W, 2 * H)), (0, 2 * H))
    im.paste(bev, (2 * W, 0))
    im.save(path)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Zero-shot goal-conditioned planning over the trajectory vocabulary.")
    ap.add_argument("--ckpt", default=None,
                    help="checkpoint (default: the most recent out/*/ckpt.pt), or an ensemble: a comma-separated "
                         "list A,B,C of checkpoints planning together with the sum of their standardized costs "
                         "(not in the paper; README Planning)")
    ap.add_argument("--data", default=None, help="dataset folder (default: the one the checkpoint was trained on)")
    ap.add_argument("--vocab", default="256",
                    help="number of candidates N (256 .. 8192), or a sweep: a comma-separated list (256,512,...,8192) "
                         "planned in one pass (each scene's rollout covers every size's candidates once; each size "
                         "picks among its own: the same costs as separate runs up to float rounding, bit for bit when "
                         "each size and their union are multiples of --batch, as 256,...,8192 with --batch 256); one "
                         "JSON per size")
    ap.add_argument("--split", default="test", help="train | val | test")
    ap.add_argument("--scenes", type=int, default=0, help="evaluate N evenly spaced scenes (0 = all)")
    ap.add_argument("--perfect-scenes", type=int, default=50,
                    help="scenes for the perfect-world-model row (it renders N views per scene; 0 = skip)")
    ap.add_argument("--batch", type=int, default=BATCH,
                    help=f"candidates per rollout call ({BATCH}: the 256 candidates and the ground truth in one call)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda | mps")
    ap.add_argument("--viz", type=int, default=0, help="write K Figure-4 style PNGs")
    ap.add_argument("--json", default=None, help="results path (default <run dir>/plan_vocab<N>_<split>.json)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random-candidate baseline")
    ap.add_argument("--costs", default=None, metavar="PATH",
                    help="also write every scene's costs to PATH (.npz: scene (S,), anchor (U,) the candidates' "
                         "indices in the vocabulary, costs (S, U+1) with the ground truth's last; an ensemble "
                         "adds model_costs (M, S, U+1), each checkpoint's own, and its costs are their "
                         "combination over the U candidates)")
    ap.add_argument("--distance-sweep", type=int, default=0, metavar="N",
                    help="diagnostic only: on N scenes (of those with goals > 10 m), learned vs perfect cost of the "
                         "ground-truth path scaled by 0.5..1.5 (does the model know how far a candidate goes?)")
    ap.add_argument("--dtype", default="auto", choices=("auto", "bf16", "fp32"),
                    help="rollout precision: bf16 autocast or fp32; auto (default): bf16 where the hardware "
                         "multiplies bf16 natively (CUDA, CPUs with AMX or AVX512-BF16), else fp32, which "
                         "runs faster there")
    ap.add_argument("--plain-rollout", action="store_true",
                    help="plan with model.rollout instead of model.plan_rollout (no shared-frame cache, no "
                         "last-frame-only block): same costs up to float rounding, ~1.4x slower; reproduces "
                         "plan numbers made before plan_rollout existed bit for bit")
    ap.add_argument("--cost", default="l2", choices=("l2", "mahalanobis"),
                    help="l2 (default): Eq. 13, ||z_{t+F} - zhat_{t+F}||^2; mahalanobis (not in the paper): the same "
                         "residual weighted by the inverse of the learned model's own F-step error covariance, "
                         "estimated on --cost-windows training windows before planning (README Planning)")
    ap.add_argument("--cost-windows", type=int, default=2048, metavar="N",
                    help="training windows whose errors estimate the covariance of --cost mahalanobis")
    ap.add_argument("--cost-shrink", type=float, default=0.5, metavar="S",
                    help="--cost mahalanobis: shrink the covariance toward its diagonal by S in [0, 1]")
    ap.add_argument("--context", type=int, default=K + 1, metavar="C",
                    help=f"context frames the planner rolls out from, 1..{K + 1} (default {K + 1}, the paper's K+1): "
                         f"the last C frames, in C-frame windows; fewer are faster (not in the paper; README Planning)")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the predictor (fuses its elementwise work; faster planning after a "
                         "one-off compile of its 8 graphs, minutes on 2 CPU cores, seconds with a warm cache; "
                         "needs a C++ compiler on CPU; not bit-identical to eager)")
    return ap.parse_args(argv)


def vocab_sizes(text):
    """--vocab: one size ("256") or a sweep ("256,512,1024") -> a list of distinct ints (checked
    against the vocabulary by data.subsample_index)."""
    try:
        sizes = [int(v) for v in str(text).split(",")]
    except ValueError:
        raise ValueError(f"--vocab {text!r}: give a positive integer (256) or a comma-separated list of them "
                         f"(256,512,1024)") from None
    if len(set(sizes)) != len(sizes):
        raise ValueError(f"--vocab {text}: a size is listed twice; list each once")
    return sizes


if __name__ == "__main__":
    args = parse_args()
    keep_freed_memory()                          # before the first rollout allocates (see its docstring)
    if args.batch < 1:
        sys.exit(f"error: --batch {args.batch}: the candidates per rollout call must be a positive integer")
    try:
        check_context(args.context)
    except ValueError as e:
        sys.exit(f"error: {e}")
    device = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        sizes = vocab_sizes(args.vocab)
        ckpt_paths = args.ckpt.split(",") if args.ckpt else [find_latest_ckpt()]
        if len(set(ckpt_paths)) != len(ckpt_paths):
            raise ValueError(f"--ckpt {args.ckpt}: a checkpoint is listed twice; an ensemble lists each once")
        loaded = [load_model(p, device) for p in ckpt_paths]                  # [(model, ckpt)], one per run
        models = [m for m, _ in loaded]
        model, ckpt = loaded[0]                     # the first names the default dataset and run folder
        data_dir = args.data or ckpt["data"]
        ds = D.Dataset(data_dir, args.split)
        full = D.load_vocab(data_dir)                                         # (V, F, 3), sorted by angle
        index = {n: D.subsample_index(len(full), n) for n in sizes}           # size n's anchors in full
    except (FileNotFoundError, D.DataError, ValueError) as e:
        sys.exit(f"error: {e}")
    if len(sizes) > 1 and args.json and "{vocab}" not in args.json:
        sys.exit(f"error: --json {args.json} with {len(sizes)} vocabulary sizes: put {{vocab}} in the path "
                 f"(e.g. --json out/sweep/plan_vocab{{vocab}}.json), which becomes each size")
    if len(sizes) > 1 and args.distance_sweep > 0:
        sys.exit("error: --distance-sweep plans the ground-truth path's scalings, not the vocabulary: give one --vocab")
    if len(models) > 1 and args.distance_sweep > 0:
        sys.exit("error: --distance-sweep diagnoses one world model: give one --ckpt")
    # A sweep plans every size's candidates in ONE rollout per scene: their union (sorted anchor
    # indices), of which size n picks among its own, vocab[at[n]]. For one size, vocab is exactly
    # its subsample and at[n] = 0..n-1: the plain single-size run.
    union = np.unique(np.concatenate(list(index.values())))                  # (U,) anchor indices
    vocab = full[union]                                                      # (U, F, 3)
    at = {n: np.searchsorted(union, index[n]) for n in sizes}                # (n,) positions in vocab
    H, W = ds.frames.shape[1:3]
    for path, (m, ck) in zip(ckpt_paths, loaded):
        if (H, W) != (m.cfg.img_h, m.cfg.img_w):
            sys.exit(f"error: {data_dir} has {H}x{W} frames but the checkpoint {path} expects {m.cfg.img_h}x"
                     f"{m.cfg.img_w}: use the dataset the model was trained on (--data)")
        if ds.meta["settings_hash"] != ck["data_hash"]:
            print(f"note: planning on {data_dir} ({ds.meta['settings_hash']}), the model {path} was trained on "
                  f"{ck['data']} ({ck['data_hash']})")
    scenes = evenly_spaced(np.arange(len(ds)), args.scenes)
    variant = ",".join(m.cfg.variant for m in models)
    labels = [model_label(m.cfg.variant, ck) for m, ck in loaded]
    label = labels[0] if len(models) == 1 else f"ensemble of {len(models)}: {' / '.join(sorted(set(labels)))}"
    whitens, cost_name = [None] * len(models), "l2"
    if args.cost == "mahalanobis":   # before --compile and autocast: the errors are measured in fp32, eager
        t0 = time.perf_counter()
        try:
            train_ds = D.Dataset(data_dir, "train", load_frames=False)
            # each model's own error covariance (an ensemble's models err in their own directions)
            whitens = [error_whitening(m, train_ds, args.cost_windows, args.cost_shrink, context=args.context).to(device)
                       for m in models]
        except (D.DataError, ValueError) as e:
            sys.exit(f"error: {e}")
        cost_name = f"mahalanobis ({min(args.cost_windows, len(train_ds))} windows, shrink {args.cost_shrink})"
        print(f"--cost {cost_name}: the learned model's {F}-step error covariance from that many training "
              f"windows, shrunk toward its diagonal ({time.perf_counter() - t0:.0f} s)")
    if args.compile:
        # The predictor is called 8 times per scene on (B, K+1, h, w, d) windows, B = --batch and
        # the remainder of the N+1 candidates (at most two shapes: 257 at N = 256 with the default
        # --batch 512, 512 and 1 at N = 512), and with plan_rollout four call signatures each
        # (n_shared = 3, 2, 1, 0; --plain-rollout: one): up to 8 graphs, compiled on the first
        # scene, then reused (and kept in inductor's disk cache).
        # Dynamo gives up on a function after recompile_limit graphs (8), so it is raised.
        # At the toy's width (128) the matmuls are small and the elementwise work between them
        # (LayerNorm, AdaLN modulation, RoPE, GELU, residual gates) dominates the time; the
        # compiler fuses it. The first scene pays the compile (excluded from the median time:
        # the first two scenes are warm-up).
        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 16)
        for m in models:
            m.predictor = torch.compile(m.predictor)
    # bf16 matmuls: ~2.5x faster planning than fp32 on a CPU with AMX (Sapphire Rapids) and on GPUs,
    # but ~2.2x SLOWER on one without native bf16 (a Skylake Xeon), where auto picks fp32 (README Precision).
    args.dtype = resolve_dtype(args.dtype, device)
    autocast = torch.autocast("cuda" if device.startswith("cuda") else "cpu", dtype=torch.bfloat16,
                              enabled=args.dtype == "bf16")
    if args.distance_sweep > 0:
        far = [i for i in scenes if np.linalg.norm(ds.poses[i, -1, :2]) > 10.0]
        r = distance_sweep(model, ds, evenly_spaced(far, args.distance_sweep), autocast, whiten=whitens[0],
                           context=args.context)
        print(f"distance sweep, {r['scenes']} {args.split} scenes: costs of the true path scaled by s "
              f"(normalized by the max over s, mean over scenes)")
        print("s        " + " ".join(f"{s:5.2f}" for s in r["scales"]))
        print("learned  " + " ".join(f"{c:5.2f}" for c in r["learned"]))
        print("perfect  " + " ".join(f"{c:5.2f}" for c in r["perfect"]))
        print(f"mean |argmin s - 1|: learned {r['argmin_err_learned']:.2f}, perfect {r['argmin_err_perfect']:.2f}, "
              f"chance (a distance-blind cost) {r['argmin_err_chance']:.2f}")
        sys.exit(0)
    sweep = len(sizes) > 1
    ctx_note = f", {args.context} context frames" if args.context != K + 1 else ""   # header and tables
    print(f"planning with {label} ({','.join(ckpt_paths)}) on {len(scenes)} "
          f"{args.split} scenes, "
          + (f"{len(vocab)} candidates" if not sweep else
             f"sizes {','.join(map(str, sizes))} ({len(vocab)} distinct candidates in one rollout per scene)")
          + f", {device}, {args.dtype}{ctx_note}")

    # --- the world model plans ---------------------------------------------------------------
    picks, sels, ranks = ({n: {} for n in sizes} for _ in range(3))           # per size, per scene
    times, all_costs = [], {}                        # all_costs[i]: (M, U+1), each model's costs
    built = {}                                       # ScoringScenes shared by every summarize()
    run_dir = os.path.dirname(ckpt_paths[0])
    suffix = "" if len(models) == 1 else f"_ensemble{len(models)}"          # an ensemble's files beside the first's
    # each size's candidates and the ground truth (last), as columns of a scene's (M, U+1) costs:
    # an ensemble standardizes over each size's own candidates, so a sweep's size n plans as a run of n
    cols = {n: np.append(at[n], len(vocab)) for n in sizes}
    viz_scenes = set(scenes[np.linspace(0, len(scenes) - 1, args.viz).astype(int)]) if args.viz else set()
    for n_done, i in enumerate(scenes):
        frames = scene_frames(ds, i)                                          # context + goal
        cand = np.concatenate([vocab, ds.poses[i, K + 1:][None]])             # + ground truth (hit rate)
        t0 = time.perf_counter()
        with autocast:
            costs = np.stack([plan_costs(m, frames, ds.actions[i, :K], cand, args.batch, args.plain_rollout, w,
                                         args.context)
                              for m, w in zip(models, whitens)])              # (M, U+1), M = 1 but for an ensemble
        own = {n: ensemble_costs(costs[:, cols[n]]) for n in sizes}           # (n+1,) each size's candidates, then the truth
        sel = {n: int(np.argmin(own[n][:-1])) for n in sizes}                 # Eq. 14 over each V_sampled
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        if n_done >= 2:
            times.append(time.perf_counter() - t0)                            # median after warm-up
        all_costs[i] = costs
        for n in sizes:
            picks[n][i], sels[n][i] = vocab[at[n][sel[n]]], sel[n]
            ranks[n][i] = int((own[n][:-1] <= own[n][-1]).sum())              # Eq. 27: ties count against
            if i in viz_scenes:
                name = f"plan_viz_{i}{suffix}.png" if not sweep else f"plan_viz_{i}_vocab{n}{suffix}.png"
                viz(ds, i, vocab[at[n]], own[n][:-1], picks[n][i], os.path.join(run_dir, name))
        if (n_done + 1) % 100 == 0:
            print(f"  {n_done + 1}/{len(scenes)} scenes")

    # --- reference rows, and the perfect world model's costs of every candidate -------------
    cv = {}
    for i in scenes:   # constant velocity: repeat the last logged action a_{t-1}
        a = np.repeat(ds.actions[i, K - 1][None], F, axis=0)
        cv[i] = D.poses_from_actions(a[None])[0]
    cv_row = summarize(ds, scenes, cv, built=built)
    ps = evenly_spaced(scenes, args.perfect_scenes) if args.perfect_scenes > 0 else []
    perfect = {}
    for i in ps:
        cand = np.concatenate([vocab, ds.poses[i, K + 1:][None]])
        views = ds.render(i, cand[:, -1], F)                                  # rendered once for every model
        with autocast:
            perfect[i] = np.stack([perfect_costs(m, ds, i, cand, views=views) for m in models])  # (M, U+1)

    gt_end = ds.poses[scenes, -1]
    for n in sizes:
        per_scene = {}
        results = summarize(ds, scenes, picks[n], ranks[n], None if sweep else times, built, per_scene)
        V = vocab[at[n]]                                                      # (n, F, 3)
        base = {}
        d_end = np.linalg.norm(V[None, :, -1, :2] - gt_end[:, None, :2], axis=-1)  # (S, n)
        base["pose oracle"] = summarize(ds, scenes, {i: V[j] for i, j in zip(scenes, d_end.argmin(1))}, built=built)
        base["constant velocity"] = cv_row
        rng = np.random.default_rng(args.seed)                                # the same draws for every size
        base["random candidate"] = summarize(ds, scenes, {i: V[rng.integers(len(V))] for i in scenes}, built=built)
        if len(ps):
            pp, pr, rho = {}, {}, []
            for i in ps:   # an ensemble's perfect row: its models' perfect costs, combined alike
                c = ensemble_costs(perfect[i][:, cols[n]])                   # (n+1,)
                pp[i], pr[i] = V[int(np.argmin(c[:-1]))], int((c[:-1] <= c[-1]).sum())
                rho.append(rank_corr(ensemble_costs(all_costs[i][:, cols[n]]), c))
            base[f"perfect world model ({len(ps)} sc.)"] = summarize(ds, ps, pp, pr, built=built)
            base[f"learned model, same {len(ps)} sc."] = summarize(ds, ps, picks[n], ranks[n], built=built)
            # The diagnostic that says WHY a model plans as it does: does it order the candidates as
            # the true futures do? 1 = the perfect model's ranking, 0 = unrelated.
            results["cost_rank_corr"] = float(np.mean(rho))
            print(f"rank correlation of the learned costs with the perfect world model's (Spearman, "
                  f"{len(ps)} scenes, {n} candidates): {results['cost_rank_corr']:.3f}")

        results.update(vocab=n, model=variant, ckpt=",".join(ckpt_paths), ensemble=len(models), split=args.split,
                       device=device, dtype=args.dtype, cost=cost_name, context=args.context,
                       rollout="plain" if args.plain_rollout else "plan_rollout",
                       # per scene: the picked vocabulary index, the ground truth's rank, EPDMS and FDE
                       # (compare two runs scene by scene)
                       per_scene=dict(scene=[int(i) for i in scenes], pick=[sels[n][i] for i in scenes],
                                      gt_rank=[ranks[n][i] for i in scenes], **per_scene),
                       baselines=base)
        if sweep:  # time_s is None: each scene planned all sizes at once (bench.py times each size)
            results["sweep"] = dict(sizes=sizes, candidates=len(vocab), time_s=float(np.median(times)) if times else None)
        table([(label, results)] + list(base.items()),
              f"zero-shot planning, {args.split} split, {n} candidates, cost {cost_name}{ctx_note} ({device})")
        path = (args.json.format(vocab=n) if args.json else
                os.path.join(run_dir, f"plan_vocab{n}_{args.split}{suffix}.json"))
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        tmp = path + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(results, fh, indent=1)
        os.replace(tmp, path)
        print(f"\nwrote {path}")
    if args.costs:  # the raw material of every number above, for analyses of one's own
        tmp = args.costs + ".tmp.npz"
        each = np.stack([all_costs[i] for i in scenes], 1)                   # (M, S, U+1)
        extra = {} if len(models) == 1 else dict(model_costs=each, ckpts=np.asarray(ckpt_paths))
        np.savez(tmp, scene=np.asarray(scenes), anchor=union,
                 costs=np.stack([ensemble_costs(c) for c in each.transpose(1, 0, 2)]), **extra)
        os.replace(tmp, args.costs)
        print(f"wrote {args.costs}")
    if sweep:
        print(f"\nsweep: {np.median(times) if times else float('nan'):.3f} s per scene for the {len(vocab)} candidates "
              f"of all {len(sizes)} sizes ({device})")
