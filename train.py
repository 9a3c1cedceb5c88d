"""
train.py -- train an action-conditioned JEPA world model on the toy driving logs.

  python train.py                    # AD-E2E-JEPA, single-step loss (Eq. 11)
  python train.py --rollout          # single-step warm start (12000 steps of batch 16), then 500 of
                                     # the teacher-forcing and rollout losses (Eq. 12, App. Eqs. 15-23)
                                     # + a ranking term over wrong futures at the last horizon (not
                                     # in the paper; README Training: it plans better)
  python train.py --rollout --rank-weight 0  # the paper's rollout loss alone
  python train.py --rollout --no-rank-final  # the ranking term at every horizon (~1.5x the cost)
  python train.py --rollout --warm-steps 0   # the rollout loss from the first step
  python train.py --model jepa-wm    # the paper's baselines: jepa-wm, dino-wm, lewm
  python train.py --no-sigreg        # the ablation the paper does not show (lambda = 0)
  torchrun --nproc_per_node=2 train.py --rollout   # data-parallel, as in nanoGPT

The script reads top to bottom: arguments, distributed setup, data (built if missing), the
frozen encoder's features (computed once and cached: the encoder never changes), the model,
the loop, the report. One checkpoint file out/<run>/ckpt.pt holds everything needed to
resume (bit-exactly on CPU) or to rebuild the model.
"""
import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict

import numpy as np
import torch
import torch.nn.functional as F_

import data as D
from model import ModelConfig, WorldModel
from sigreg import SIGReg

K, F = D.K, D.F


# -----------------------------------------------------------------------------------------
# The losses. Shapes: z (B, T, h, w, d) latents of T consecutive frames, a (B, T-1, 3) actions.

def sigreg_groups(z):
    """(B, T, h, w, d) -> (T*h*w, B, d): every patch location and time step is its own group
    of B samples (Eq. 10). LeWM's (B, T, 1, 1, d) gives one group per time step."""
    B, T, h, w, d = z.shape
    return z.permute(1, 2, 3, 0, 4).reshape(T * h * w, B, d)


def single_step_loss(model, z, a, target):
    """Eq. 11 prediction term (Eq. 9): MSE(Pred(z_{t-K:t}, a_{t-K:t}), sg(z_{t-K+1:t+1})).
    z: (B, K+2, ...) latents; target: the same latents (detached unless lewm); a: (B, K+1, 3)."""
    z_hat = model.predict(z[:, :K + 1], a[:, :K + 1])          # (B, K+1, h, w, d)
    return F_.mse_loss(z_hat, target[:, 1:K + 2]), z_hat


def rollout_loss(model, z, a, target, return_parts=False):
    """Eq. 12 without SIGReg: (L_TF + L_2 + ... + L_F) / F, with
      L_TF = ((K+1) L[0] + sum_{k=1}^{F-1} L[k]) / (K+F)                     (App. Eq. 18)
      L[0] = MSE over the whole first window, L[k] = MSE on the window's last frame
      L_k  = MSE(zhat^AR_{t+k}, sg(z_{t+k})), k = 2..F, from ONE autoregressive rollout whose
             context is detached before every predictor call after the first (App. Eqs. 19-23).
    z: (B, K+1+F, h, w, d); a: (B, K+F, 3). Returns (loss, dict of terms)."""
    B, T = z.shape[:2]
    assert T == K + 1 + F, f"rollout loss needs K+1+F = {K + 1 + F} frames, got {T}"
    # Teacher forcing: the F windows z_{t+k-K : t+k}, k = 0..F-1, stacked into one batch.
    win = torch.stack([z[:, k:k + K + 1] for k in range(F)], 1)            # (B, F, K+1, h, w, d)
    act = torch.stack([a[:, k:k + K + 1] for k in range(F)], 1)            # (B, F, K+1, 3)
    out = model.predict(win.flatten(0, 1), act.flatten(0, 1))             # (B*F, K+1, h, w, d)
    out = out.unflatten(0, (B, F))                                         # (B, F, K+1, h, w, d)
    L = [F_.mse_loss(out[:, 0], target[:, 1:K + 2])]                       # L[0]: whole window
    L += [F_.mse_loss(out[:, k, -1], target[:, K + 1 + k]) for k in range(1, F)]   # L[k]: last frame
    l_tf = ((K + 1) * L[0] + sum(L[1:])) / (K + F)                          # Eq. 18
    # Autoregressive rollout from z_{t-K:t}, reusing the teacher-forced first prediction.
    z_ar = model.rollout(z[:, :K + 1], a[:, :K], a[:, K:K + F], tbptt=True, first_pred=out[:, 0, -1])
    L_ar = [F_.mse_loss(z_ar[:, k - 1], target[:, K + k]) for k in range(2, F + 1)]  # Eq. 23
    loss = (l_tf + sum(L_ar)) / F                                           # Eq. 12 (prediction part)
    terms = {"tf": l_tf.item(), **{f"ar{k}": L_ar[k - 2].item() for k in (2, F)}}
    if return_parts:
        return loss, terms, {"L": L, "tf": l_tf, "ar": L_ar, "z_ar": z_ar}
    return loss, terms


RANK_HARD_YAW = 0.06   # the hard negatives' largest extra heading change per step, rad (--rank-hard-yaw)


def rank_negatives(fut, n_batch, n_hard=0, gen=None, yaw=RANK_HARD_YAW):
    """The wrong futures the ranking term below compares against, (B, n_batch + n_hard, F, 3):
      - n_batch in-batch negatives: sample b takes the future actions of samples b+1..b+n_batch
        (mod B), realistic trajectories like the vocabulary's but mostly easy to tell apart;
      - n_hard perturbations of b's own future: every step's translation times s ~ U(0.6, 1.4)
        (the whole path scaled by s, headings kept: distance, what the learned costs miss most,
        README Findings) and every step's heading change plus d ~ U(-yaw, yaw) rad (the default
        0.06: a yaw rate +-0.12 rad/s off the real one; --rank-hard-yaw). Over F = 8 steps d turns
        the final heading by up to 8 * 0.06 = 0.48 rad and moves the final pose sideways by metres,
        so at the default most hard negatives differ in direction more than in distance;
        yaw = 0 keeps the real path's shape exactly and varies the distance alone.
    fut: (B, F, 3) the real future actions a_t..a_{t+F-1}."""
    B, out = fut.shape[0], []
    if not 0 <= n_batch < B:
        raise ValueError(f"the ranking term needs fewer in-batch negatives than the batch size, got {n_batch} for {B}")
    if n_batch:
        nb = (torch.arange(B, device=fut.device)[:, None] + torch.arange(1, n_batch + 1, device=fut.device)) % B
        out.append(fut[nb])                                                # (B, n_batch, F, 3)
    if n_hard:
        s = 0.6 + 0.8 * torch.rand(B, n_hard, 1, 1, generator=gen, device=fut.device, dtype=fut.dtype)
        # 2 * yaw * r - yaw, not yaw * (2r - 1): at yaw = 0.06 the same float operations as the
        # runs made before the flag existed (0.12 r - 0.06), so they reproduce bit for bit
        d = 2 * yaw * torch.rand(B, n_hard, 1, 1, generator=gen, device=fut.device, dtype=fut.dtype) - yaw
        out.append(torch.cat([fut[:, None, :, :2] * s, fut[:, None, :, 2:] + d], -1))   # (B, n_hard, F, 3)
    return torch.cat(out, 1)


def ranking_loss(model, z, a, target, z_ar, neg, temp, min_sep=1.0, horizon=F, final_only=False):
    """Not in the paper (--rank-weight; on in --rollout by default, final_only; --rank-weight 0 is the
    paper's loss alone; README Training and Findings): a listwise ranking term over candidate
    futures, the order the planner needs (Eq. 14 picks the argmin of Eq. 13's cost). For sample b
    the candidates are its own future actions (j = 0) and M wrong ones neg[b] (rank_negatives),
    all rolled out from b's context. At every horizon k = 1..H (H = horizon, F by default),
        c_{b,j,k} = mean over (h, w, d) of (zhat^j_{t+k} - sg(z_{t+k}))^2
        L_rank    = mean_{b,k} -log softmax_j(-c_{b,j,k} / tau_k)[j = 0],
        tau_k     = temp * mean_b sg(c_{b,0,k})   (relative: scale-free as the errors shrink),
    so each step's prediction must be closest to the real future under the real action (true of
    a perfect world model, whose cost under the real action is 0). A negative whose pose at t+k
    is within min_sep m and 0.1 rad of the real one is left out at that k: it is not a wrong
    future. z_ar (B, F, ...): the real actions' rollout, reused from rollout_loss; the negatives'
    rollouts use the same truncated backprop (Eq. 21). neg: (B, M, F, 3).
    A horizon H < F (--rank-horizon) rolls the negatives out H steps only: step k's prediction
    depends on the first k actions alone, so the terms k <= H are the same as with H = F, for
    H of the F predictor calls. Those are the cheap ones: the first K+1-k frames of step k's
    window are shared context (run once per sample), so call k runs min(k, K+1) of its K+1
    frames per negative (H = 4 runs 10 of H = 8's 26 frames; on 2 CPU cores, with each call's
    fixed cost, it still took half to 2/3 of the term's extra time per step, and it planned
    worse than H = 8: the planner reads the cost at F, README Findings).
    final_only (--rank-final): the term at k = F alone, the cost the planner reads. With the
    truncated backprop its gradient flows through the negatives' last predictor call only (their
    windows are detached), so their first F-1 calls run without autograd: the same gradient as the
    k = F part of the full term, for under half the full term's extra time per step (README Training).
    Returns (loss, the share of (negative, k) pairs kept)."""
    if not 1 <= horizon <= F:
        raise ValueError(f"the ranking term's horizon must be in 1..{F}, got {horizon}")
    if final_only and horizon != F:
        raise ValueError(f"final_only ranks at k = F = {F}; it conflicts with horizon {horizon}")
    neg, z_ar = neg[:, :, :horizon], z_ar[:, :horizon]                   # (B, M, H, 3), (B, H, ...)
    B, M, H = neg.shape[:3]
    fut = a[:, K:K + H]                                                    # (B, H, 3) a_t..a_{t+H-1}
    nf = neg.flatten(0, 1)                                                 # (B*M, H, 3)
    # Sample b's M wrong futures are rows b*M .. b*M+M-1 and share its context: their context frames
    # run once per sample (shared_context, the planner's KV cache; the same values and gradients).
    if final_only:
        with torch.no_grad():                                              # calls 1..F-1: zhat_{t+1..t+F-1}
            z_pre = model.rollout(z[:, :K + 1], a[:, :K], nf[:, :F - 1], shared_context=True)
        # call F: the window zhat_{t+F-K-1..t+F-1} (F-1 >= K+1 predictions, no context frame left)
        # under a_{t+F-K-1..t+F-1} (Eq. 22's window at j = F), with gradient
        z_neg = model.predict(z_pre[:, -(K + 1):], nf[:, F - 1 - K:F])[:, -1:]   # (B*M, 1, h, w, d)
        z_ar, ks = z_ar[:, -1:], slice(K + F, K + F + 1)                   # k = F only
    else:
        z_neg = model.rollout(z[:, :K + 1], a[:, :K], nf, tbptt=True,
                              shared_context=True)                         # (B*M, H, h, w, d)
        ks = slice(K + 1, K + 1 + H)                                       # k = 1..H
    z_all = torch.cat([z_ar[:, None], z_neg.unflatten(0, (B, M))], 1)      # (B, 1+M, H', h, w, d)
    cost = (z_all - target[:, None, ks]).pow(2).flatten(3).mean(-1)        # (B, 1+M, H'), H' = 1 or H
    with torch.no_grad():
        # where each candidate takes the car (data.poses_from_actions: Eq. 3 composed), (B, ., H, 3)
        p_true = D.poses_from_actions(fut.detach().cpu().double().numpy())
        p_neg = D.poses_from_actions(neg.detach().cpu().double().numpy())
        d = p_neg - p_true[:, None]                                        # (B, M, H, 3)
        if final_only:
            d = d[:, :, -1:]                                               # (B, M, 1, 3): the poses at t+F
        near = (np.hypot(d[..., 0], d[..., 1]) < min_sep) & (np.abs(D.wrap_angle(d[..., 2])) < 0.1)
        near = torch.from_numpy(near).to(cost.device)                      # (B, M, H)
        keep = torch.cat([torch.ones_like(near[:, :1]), ~near], 1)         # (B, 1+M, H); j = 0 always kept
        tau = temp * cost[:, 0].mean(0).clamp_min(1e-8)                    # (H,)
    logits = (-cost / tau).masked_fill(~keep, float("-inf"))               # (B, 1+M, H)
    loss = -torch.log_softmax(logits, dim=1)[:, 0].mean()
    return loss, keep[:, 1:].float().mean().item()


def latents(model, x):
    """What each variant predicts in: lewm encodes frames (trained encoder, CLS -> MLP),
    ad-e2e-jepa projects the cached frozen features, jepa-wm / dino-wm use them as they are."""
    variant = model.cfg.variant
    if variant == "lewm":
        return model.project(model.encode(x))
    return model.project(x) if variant == "ad-e2e-jepa" else x


def compute_loss(model, batch, cfg, sigreg, step_gen, with_rank=True):
    """All variants' objectives. batch: dict with 'x' (encoder features or frames) and 'a'.
    with_rank=False skips the ranking term on this step (--rank-every)."""
    raw = model
    variant = raw.cfg.variant
    z = latents(raw, batch["x"])
    # sg(z) (Eq. 9) for ad-e2e-jepa's projected targets; lewm trains end to end (no stop-
    # gradient); jepa-wm / dino-wm targets are frozen encoder patches (no gradient anyway).
    # --target-grad (not in the paper) drops the stop-gradient: the projector is then also
    # trained to make its targets predictable, as LeWM trains its encoder (SIGReg alone
    # prevents the collapse).
    target = z.detach() if variant == "ad-e2e-jepa" and not cfg.get("target_grad") else z
    if cfg["rollout"]:
        pred, terms, parts = rollout_loss(model, z, batch["a"], target, return_parts=True)
    else:
        pred, _ = single_step_loss(model, z, batch["a"], target)
        terms = {}
    loss, terms["pred"] = pred, pred.item()
    if cfg["rollout"] and cfg.get("rank_weight", 0) > 0 and raw.training and with_rank:
        # Training only: the validation loss stays Eq. 12's, comparable with runs without the term.
        # The hard negatives' draws come from their own generator, seeded per step like SIGReg's.
        g = torch.Generator(device=step_gen.device).manual_seed(step_gen.initial_seed() + 1)
        n_hard = cfg.get("rank_hard", 0)
        neg = rank_negatives(batch["a"][:, K:K + F], cfg["rank_negatives"] - n_hard, n_hard, g,
                             yaw=cfg.get("rank_hard_yaw", RANK_HARD_YAW))
        rank, kept = ranking_loss(raw, z, batch["a"], target, parts["z_ar"], neg, cfg["rank_temp"],
                                  horizon=cfg.get("rank_horizon", F), final_only=cfg.get("rank_final", False))
        loss = loss + cfg["rank_weight"] * rank
        terms["rank"], terms["rank_kept"] = rank.item(), kept
    if variant in ("ad-e2e-jepa", "lewm") and cfg["sigreg_weight"] > 0:
        # Eq. 10 over every frame of the window (t-K..t+1, or t-K..t+F with --rollout).
        reg = sigreg(sigreg_groups(z), generator=step_gen)
        loss = loss + cfg["sigreg_weight"] * reg
        terms["sigreg"] = reg.item()
    terms["loss"] = loss.item()
    return loss, terms


class Objective(torch.nn.Module):
    """The world model and its loss in one module, so that DDP wraps a forward() that runs
    the whole objective (DDP only synchronizes gradients of work done inside forward())."""

    def __init__(self, model, cfg, sigreg):
        super().__init__()
        self.model, self.cfg, self.sigreg = model, cfg, sigreg

    def forward(self, batch, step_gen, with_rank=True):
        return compute_loss(self.model, batch, self.cfg, self.sigreg, step_gen, with_rank)


def lr_at(step, cfg):
    """Linear warm-up, then cosine decay to 10 % of the peak."""
    if step < cfg["warmup_steps"]:
        return cfg["lr"] * (step + 1) / cfg["warmup_steps"]
    p = (step - cfg["warmup_steps"]) / max(1, cfg["max_steps"] - cfg["warmup_steps"])
    return cfg["lr"] * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0))))


@torch.no_grad()
def encode_frames(model, frames, device, cache_dir=None, chunk=256, mirror=False):
    """Frozen-encoder features of every frame: (n, Hp, Wp, D) float32 on CPU.
    frames: (n, H, W, 3) uint8, or a data.Dataset opened with load_frames=False, whose frames are
    then decoded only where needed: every 97th for the cache's key, all of them (chunk by chunk,
    never all at once) only when the cache misses.
    The encoder never changes, so the features are computed once and cached on disk, keyed by
    a hash of the encoder's weights and of the frames (a different encoder or dataset never
    reuses a stale cache). mirror=True: the features of the frames flipped left-right (--mirror;
    a ViT is not flip-equivariant, so they are not the flipped features of the frames)."""
    lazy = isinstance(frames, D.Dataset)
    shape = frames.frame_shape if lazy else frames.shape                        # (n, H, W, 3)
    read = frames.read_frames if lazy else (lambda idx: frames[idx])           # frames[idx], decoded if lazy
    path = None
    if cache_dir is not None:
        h = hashlib.sha256()
        for k, v in sorted(model.encoder.state_dict().items()):
            h.update(k.encode()); h.update(v.cpu().numpy().tobytes())
        h.update(np.ascontiguousarray(read(np.arange(0, shape[0], 97))).tobytes()); h.update(str(tuple(shape)).encode())
        if mirror:
            h.update(b"mirror")
        path = os.path.join(cache_dir, f"enc_{h.hexdigest()[:16]}.pt")
        if os.path.exists(path):
            # Memory-mapped: the 3.3 GB of the default's training features are paged in as the
            # batches touch them (and shared between DDP ranks) instead of read and copied up
            # front, ~20 s at every start. The values are the same.
            return torch.load(path, mmap=True)
    # Filled in place, chunk by chunk: a list of chunks and a torch.cat would hold every feature
    # twice at the end (at 288 training maps: 2 x 13.7 GB, more than the machine has).
    # On a CPU the encoder runs 32 frames at a time: their activations then stay in cache (256
    # frames' MLP activations are 68 MB), ~1.5x faster, and a frame's features do not depend on
    # the other frames of its batch (the same bits here). A GPU takes the whole chunk.
    sub = 32 if torch.device(device).type == "cpu" else chunk
    out = None
    for i in range(0, shape[0], chunk):
        x = torch.from_numpy(read(np.arange(i, min(i + chunk, shape[0])))).to(device).permute(0, 3, 1, 2)   # (n, 3, H, W) uint8
        if mirror:
            x = x.flip(-1)                                                        # left <-> right
        f = torch.cat([model.encode(x[j:j + sub, None]) for j in range(0, len(x), sub)])   # (n, 1, Hp, Wp, D)
        f = f.squeeze(1).float().cpu()                                            # (n, Hp, Wp, D)
        if out is None:
            out = torch.empty((shape[0], *f.shape[1:]))                           # (N, Hp, Wp, D)
        out[i:i + len(f)] = f
    if path is not None:
        os.makedirs(cache_dir, exist_ok=True)
        save_atomic(out, path)
    return out


# Mirroring a sample left-right (--mirror, not in the paper). The camera sits on the ego's
# centre line and its principal point is the image centre, so the left-right flipped view is
# exactly the view of the mirrored world (Y -> -Y in the ego frame; tested in test_data.py);
# the mirrored ego motion is a = (dx, dy, dtheta) -> (dx, -dy, -dtheta). A mirrored window is
# a window of a left-hand-traffic version of the same map, for the cost of one more feature
# cache. Measured with the default recipe: no better planning than without it (README Findings:
# a reflected map is not a new map).
MIRROR = torch.from_numpy(D.MIRROR).float()


def make_batch(ds, feats, idx, T, device, variant, off=None, flip=None, feats_flip=None):
    """Windows idx (B,) -> {'x': (B, T, ...) features or frames, 'a': (B, T-1, 3) actions}.
    off (B,): the sample starts `off` frames into its window (frames win[idx, off:off+T]).
    flip (B,) bool: mirror those samples (features from feats_flip, the flipped frames' cache)."""
    rows = np.asarray(idx)[:, None]                                         # (B, 1)
    off = np.zeros(len(rows), int) if off is None else np.asarray(off)
    cols = off[:, None] + np.arange(T)                                      # (B, T) positions in the window
    fr = ds.win[rows, cols]                                                 # (B, T) frame indices
    if variant == "lewm":
        x = torch.from_numpy(ds.frames[fr]).permute(0, 1, 4, 2, 3)          # (B, T, 3, H, W) uint8
    else:
        x = feats[torch.from_numpy(fr)]                                     # (B, T, Hp, Wp, D)
    a = torch.from_numpy(ds.actions[rows, cols[:, :-1]]).float()            # (B, T-1, 3)
    if flip is not None and flip.any():
        m = torch.from_numpy(np.asarray(flip, bool))                        # (B,)
        if variant == "lewm":
            x[m] = x[m].flip(-1)                                            # flip W of (b, T, 3, H, W)
        else:
            x[m] = feats_flip[torch.from_numpy(fr[flip])]                   # (b, T, Hp, Wp, D)
        a[m] = a[m] * MIRROR
    return {"x": x.to(device), "a": a.to(device)}


@torch.no_grad()
def latent_stats(model, ds, feats, device, variant, n=512):
    """Collapse tracking: per-dimension std of the projected latents and their effective rank
    exp(H(sigma / sum sigma)) over n validation frames."""
    raw = model
    idx = np.linspace(0, len(ds) - 1, min(n, len(ds))).astype(int)
    b = make_batch(ds, feats, idx, 1, device, variant)
    z = latents(raw, b["x"])
    z = z.flatten(0, -2).float()                                            # (n * tokens, d)
    sv = torch.linalg.svdvals(z - z.mean(0))
    p = sv / sv.sum()
    return {"z_std": z.std(0).mean().item(), "z_std_min": z.std(0).min().item(),
            "eff_rank": torch.exp(-(p * torch.log(p + 1e-12)).sum()).item(), "dim": z.shape[1]}


@torch.no_grad()
def action_ranking(model, ds, feats, device, variant, n=64, seed=0):
    """The diagnostic that moves before planning does: for n validation windows, predict
    z_{t+1} under the true action a_t and under the a_t of the n-1 other windows; the share of
    windows where the true action gives the prediction closest to the real z_{t+1} (hit@1),
    or ranks in the top 5 (hit@5). Chance is 1/n and 5/n. A predictor that ignores its
    action scores chance here even when its loss looks fine."""
    raw = model
    h, w = raw.cfg.latent_grid
    n = n if h * w <= 8 else 16        # the dense variants' n*n rollouts are 64x costlier per window
    idx = np.random.default_rng(seed).choice(len(ds), size=min(n, len(ds)), replace=False)
    b = make_batch(ds, feats, idx, K + 2, device, variant)
    z = latents(raw, b["x"])
    n = len(idx)
    ctx = z[:, :K + 1].repeat_interleave(n, 0)                          # (n*n, K+1, h, w, d): window i, action j
    a = b["a"][:, :K + 1].repeat_interleave(n, 0).clone()                # (n*n, K+1, 3)
    a[:, -1] = b["a"][:, K].repeat(n, 1)                                 # swap in a_t of window j
    # Window i's n rows differ only in the last frame's action, and the predictor is frame-causal:
    # its first K frames are computed once per window (n_shared=K, groups of n rows) and only the
    # last frame's output (last_only), as the planner does (model.py, plan_rollout). Calls of
    # whole windows, ~1024 rows each.
    rows, pred = max(1, 1024 // n) * n, []
    for c in range(0, n * n, rows):
        zc, ac = ctx[c:c + rows], a[c:c + rows]                          # len(zc) // n whole windows
        pred.append(raw.predict(zc, ac, n_shared=K, last_only=True, groups=len(zc) // n)[:, -1])
    pred = torch.cat(pred)                                               # (n*n, h, w, d)
    d = (pred.view(n, n, -1) - z[:, K + 1].reshape(n, 1, -1)).pow(2).sum(-1)   # (n, n) distances
    rank = (d < d.diagonal()[:, None]).sum(1)                            # how many beat the true action
    copy = F_.mse_loss(z[:, K], z[:, K + 1]).item()                      # "repeat the last frame" baseline
    return {"act_hit1": (rank < 1).float().mean().item() * 100, "act_hit5": (rank < 5).float().mean().item() * 100,
            "copy_mse": copy}


def save_atomic(obj, path):
    # The temporary name is the writer's own: two runs on one dataset at the same time (two seeds
    # side by side, or the test suite's parallel runs) may both write its feature cache, and with
    # one shared name the second would truncate the file the first is about to rename into place.
    tmp = f"{path}.tmp-{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)                  # atomic on POSIX: a crash never leaves half a file


def plot_curves(history, path):
    """Training curves as a PNG with PIL alone (log-scale losses against step)."""
    from PIL import Image, ImageDraw
    W, H, pad = 720, 360, 40
    im = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(im)
    keys = [k for k in ("loss", "pred", "sigreg", "tf", "ar8", "val_loss") if any(k in h for h in history)]
    colors = ["black", "blue", "green", "orange", "red", "purple"]
    pts = {k: [(h["step"], h[k]) for h in history if k in h and h[k] > 0] for k in keys}
    allv = [v for k in pts for _, v in pts[k]]
    if not allv:
        return
    lo, hi = math.log10(min(allv)), math.log10(max(allv)) + 1e-9
    smax = max(h["step"] for h in history) or 1
    for k, c in zip(keys, colors):
        xy = [(pad + (W - 2 * pad) * s / smax, H - pad - (H - 2 * pad) * (math.log10(v) - lo) / (hi - lo + 1e-9))
              for s, v in pts[k]]
        if len(xy) > 1:
            d.line(xy, fill=c, width=2)
        d.text((W - pad - 90, pad + 14 * keys.index(k)), k, fill=c)
    d.rectangle([pad, pad, W - pad, H - pad], outline="gray")
    d.text((pad, H - pad + 8), f"step 0 .. {smax}   (log10 loss {lo:.2f} .. {hi:.2f})", fill="black")
    im.save(path)


# The single-step schedule's default length (README "Training": chosen from the planning-vs-budget
# table; reproduce.sh's STEPS defaults to it).
DEFAULT_STEPS = 3000
# The single-step default's batch, which is also the batch the peak LR is quoted at.
DEFAULT_BATCH = 64
# --rollout's single-step warm start: 12000 steps of batch 16 (peak LR 5e-4 by peak_lr below), since
# the forty-seventh session; 8000 x 16 in the forty-fifth and forty-sixth, and until then `python
# train.py`'s 3000 x 64. A batch-16 step costs about a third of a batch-64 one on the 2-core CPUs
# measured, and the rollout phase at batch 16 (DEFAULT_ROLLOUT_BATCH) pays for the extra 4000 steps.
# Over 3 seeds it plans better than 8000 x 16 with a batch-32 rollout phase, in less time (README
# "Training", "How the default was chosen"). reproduce.sh's WARM defaults to it.
DEFAULT_WARM_STEPS = 12000
DEFAULT_WARM_BATCH = 16
# --rollout's batch after a warm start or --init (the rollout phase's; a rollout sample costs ~8x a
# single-step one): 16 since the forty-seventh session, 32 until then. Halving it takes its 500
# steps from ~900 s to ~400 s for a small loss in planning, which the 4000 more warm-start steps it
# pays for more than make up (README "Training"). reproduce.sh's RBATCH defaults to it. The
# rollout loss from the first step (--warm-steps 0, the paper's schedule) keeps 1000 x 32.
DEFAULT_ROLLOUT_BATCH = 16
SCRATCH_ROLLOUT_BATCH = 32
# The weight of the ranking term that --rollout adds by default (not in the paper; README
# "Training", "How the default was chosen": the term at the last horizon alone, --rank-final,
# gave 58.5 EPDMS, 6.42 m FDE and 55 % hit@5 over 3 seeds vs 57.5 / 6.81 / 51 % for the paper's
# rollout loss alone, for 1.45x the rollout phase's time). reproduce.sh's RANK defaults to it.
DEFAULT_RANK_WEIGHT = 0.3


def adamw(params, lr, weight_decay):
    """AdamW (betas 0.9, 0.95) with weight decay on the matrices only (dim >= 2), not on biases,
    LayerNorm gains or LayerScale. transfer.py trains its head with the same optimizer.
    foreach=True: the update as a few multi-tensor ops per parameter group instead of a loop of ops
    over the parameter tensors. It is torch's default on CUDA only; on a CPU it does the same
    elementwise operations in the same order: the weights, optimizer state and losses of a
    300 + 40-step --rollout run are bit-equal to the per-tensor loop's, a little faster (python
    bench.py prints the ratio). fused=True is ~5x faster than the loop (~5 ms of a ~90-ms batch-16
    step on 2 AVX2 cores) but rounds differently: every trained weight would change its bits."""
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=(0.9, 0.95), foreach=True)


def peak_lr(batch):
    """The default peak LR at a global batch: 1e-3 * sqrt(batch / 64) (LR ~ sqrt(batch), the paper's
    scaling). One function for the single-step run and --rollout's warm start, so that the warm
    start at --warm-batch-size B is `python train.py --batch-size B` by construction."""
    return 1e-3 * math.sqrt(batch / DEFAULT_BATCH)


def default_batch(rollout, warm_steps, init):
    """--batch-size's default: the single-step recipe's 64; --rollout's 16 for its rollout phase after a
    warm start (warm_steps None, its default, or > 0) or another run's weights (init), and 32 for
    the rollout loss from the first step (--warm-steps 0 without --init)."""
    if not rollout:
        return DEFAULT_BATCH
    return SCRATCH_ROLLOUT_BATCH if warm_steps == 0 and not init else DEFAULT_ROLLOUT_BATCH


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Train an AD-E2E-JEPA world model (or a baseline) on the toy world.")
    ap.add_argument("--model", default="ad-e2e-jepa", help="ad-e2e-jepa | jepa-wm | dino-wm | lewm")
    ap.add_argument("--rollout", action="store_true", help="Eq. 12: teacher forcing over F windows + rollout losses")
    ap.add_argument("--warm-steps", type=int, default=None,
                    help=f"with --rollout: single-step steps (the single-step recipe at batch --warm-batch-size, "
                         f"peak LR 1e-3*sqrt(batch/64)) before the rollout phase; default {DEFAULT_WARM_STEPS}, "
                         f"0 = rollout loss from the first step (README Training)")
    ap.add_argument("--warm-batch-size", type=int, default=None,
                    help=f"with --rollout: the warm start's global batch (default {DEFAULT_WARM_BATCH}); its peak LR "
                         "follows it as 1e-3*sqrt(batch/64), so --warm-steps 3000 --warm-batch-size 64 is "
                         "`python train.py` (the warm start until the forty-fifth session) and --warm-steps 6000 "
                         "--warm-batch-size 32 is `python train.py --batch-size 32 --max-steps 6000` (README Training)")
    ap.add_argument("--no-sigreg", action="store_true", help="ablation: lambda = 0")
    ap.add_argument("--counterfactual", action="store_true",
                    help="also train on the dataset's counterfactual windows (not in the paper; see README)")
    ap.add_argument("--encoder", default=None,
                    help="frozen encoder weights from pretrain.py (default: the fixed-seed random ViT)")
    ap.add_argument("--init", default=None,
                    help="start from another run's weights (e.g. fine-tune a single-step model with --rollout); "
                         "fresh optimizer and schedule")
    ap.add_argument("--target-grad", action="store_true",
                    help="no stop-gradient on the ad-e2e-jepa targets (not in the paper; see README Findings)")
    ap.add_argument("--sigreg-weight", type=float, default=0.09, help="lambda of Eqs. 11-12 (paper: 0.09)")
    ap.add_argument("--sigreg-directions", type=int, default=256,
                    help="random directions M of SIGReg (paper: 1024; 256 is 4x cheaper on CPU, see README)")
    ap.add_argument("--data", default="data/toy", help="dataset folder (built automatically if missing)")
    ap.add_argument("--tiny-data", action="store_true", help="build/use the tiny dataset (tests)")
    ap.add_argument("--out", default="out", help="runs folder; the run goes to OUT/<name>")
    ap.add_argument("--name", default=None, help="run name: the run goes to OUT/NAME (default: from the model and flags)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help=f"optimizer steps (default {DEFAULT_STEPS}; --rollout: 500 after the warm start, 1000 with "
                         "--warm-steps 0; see the README's planning-vs-budget table)")
    ap.add_argument("--batch-size", type=int, default=None,
                    help=f"global batch, split across DDP ranks (default {DEFAULT_BATCH}; --rollout {DEFAULT_ROLLOUT_BATCH}, "
                         f"{SCRATCH_ROLLOUT_BATCH} with --warm-steps 0)")
    ap.add_argument("--lr", type=float, default=None, help="peak LR (default 1e-3 * sqrt(batch/64))")
    ap.add_argument("--warmup-steps", type=int, default=100)
    ap.add_argument("--weight-decay", type=float, default=0.05)
    ap.add_argument("--grad-clip", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-interval", type=int, default=250, help="steps between validation + checkpoint")
    ap.add_argument("--log-interval", type=int, default=50)
    ap.add_argument("--resume", action="store_true", help="continue OUT/<run>/ckpt.pt")
    ap.add_argument("--stop-at-step", type=int, default=None,
                    help="save a checkpoint and exit at this step, as if interrupted (tests resume with it)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda | mps")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the predictor (fuses its elementwise work; a one-off compile of minutes "
                         "on a CPU; needs a C++ compiler on CPU; not bit-identical to eager)")
    ap.add_argument("--pred-depth", type=int, default=None, help="predictor depth (default from model.py)")
    ap.add_argument("--pred-dim", type=int, default=None, help="predictor width (default from model.py)")
    ap.add_argument("--adaln-init", default=None, help="zero | small (modulation layer init)")
    ap.add_argument("--rank-weight", type=float, default=None,
                    help=f"weight of a ranking term over wrong futures in the rollout phase (not in the paper; "
                         f"README Training); default {DEFAULT_RANK_WEIGHT} with --rollout for ad-e2e-jepa, else 0; "
                         f"--rank-weight 0 = the paper's rollout loss alone")
    ap.add_argument("--rank-negatives", type=int, default=3, help="negatives per sample for --rank-weight")
    ap.add_argument("--rank-hard", type=int, default=0,
                    help="how many of the --rank-negatives are perturbations of the real future (distance, yaw "
                         "rate) instead of other samples' futures")
    ap.add_argument("--rank-hard-yaw", type=float, default=RANK_HARD_YAW,
                    help="the hard negatives' largest extra heading change per step, rad (default 0.06; 0: the "
                         "real path scaled in length only, negatives that differ in distance alone)")
    ap.add_argument("--rank-temp", type=float, default=0.1,
                    help="--rank-weight's temperature, relative to the mean true-action error")
    ap.add_argument("--rank-horizon", type=int, default=F,
                    help=f"--rank-weight's last horizon: the negatives are rolled out this many steps "
                         f"(1..{F}, default {F}: all of them)")
    ap.add_argument("--rank-every", type=int, default=1,
                    help="--rank-weight on every N-th step only (default 1: every step); the other steps "
                         "are plain rollout steps, so the term costs about 1/N of its time")
    ap.add_argument("--rank-final", action=argparse.BooleanOptionalAction, default=None,
                    help=f"the ranking term at the last horizon k = {F} alone (the cost the planner reads): the "
                         f"negatives' first {F - 1} predictor calls then run without autograd, under half the "
                         f"term's extra time per step. Default: on, unless --rank-horizon < {F}; "
                         f"--no-rank-final ranks at every horizon 1..--rank-horizon")
    ap.add_argument("--mirror", type=float, default=0.0,
                    help="fraction of training samples mirrored left-right, frames and actions (not in the "
                         "paper; README Findings); needs a second feature cache as large as the first")
    ap.add_argument("--pred-residual", action="store_true",
                    help="predictor outputs z_j + delta (not in the paper; README 'Findings')")
    args = ap.parse_args(argv)
    # The ranking term's defaults (README Training, "How the default was chosen"): on for the
    # --rollout phase of ad-e2e-jepa, at the last horizon alone; off otherwise (the single-step
    # objective has no wrong futures to rank, and the baselines keep their papers' objectives).
    tuned = [f for f in ("rank_negatives", "rank_hard", "rank_hard_yaw", "rank_temp", "rank_horizon", "rank_every",
                         "rank_final")
             if getattr(args, f) != ap.get_default(f)]
    if args.rank_weight is None:
        args.rank_weight = DEFAULT_RANK_WEIGHT if args.rollout and args.model == "ad-e2e-jepa" else 0.0
    if tuned and args.rank_weight == 0:
        fix = ("add --rollout (it is a rollout-phase loss) or drop the flag" if not args.rollout else
               f"add --rank-weight (--model {args.model} has it off by default) or drop the flag"
               if args.model != "ad-e2e-jepa" else "drop the flag or --rank-weight 0")
        sys.exit(f"error: --{tuned[0].replace('_', '-')} tunes the ranking term, which is off: {fix}")
    if args.rank_final is None:
        args.rank_final = args.rank_weight > 0 and args.rank_horizon == F
    return args


# -----------------------------------------------------------------------------------------
if __name__ == "__main__":
    args = parse_args()
    t_start = time.time()
    # --- distributed setup (nanoGPT style: torchrun sets RANK / WORLD_SIZE / LOCAL_RANK) ----
    ddp = int(os.environ.get("RANK", -1)) != -1
    if args.device == "auto":
        device = "cuda" if torch.cuda.is_available() else ("mps" if torch.backends.mps.is_available() else "cpu")
    else:
        device = args.device
    if ddp:
        import torch.distributed as dist
        from torch.nn.parallel import DistributedDataParallel as DDP
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
        if device.startswith("cuda"):
            device = f"cuda:{int(os.environ['LOCAL_RANK'])}"
            torch.cuda.set_device(device)
    else:
        rank, world = 0, 1
    master = rank == 0
    print0 = lambda *a, **k: print(*a, **k, flush=True) if master else None
    if args.model not in ("ad-e2e-jepa", "jepa-wm", "dino-wm", "lewm"):
        sys.exit(f"error: unknown --model {args.model!r}: choose ad-e2e-jepa, jepa-wm, dino-wm or lewm")
    if args.no_sigreg and args.model in ("jepa-wm", "dino-wm"):
        sys.exit(f"error: --no-sigreg conflicts with --model {args.model}, which has no SIGReg term to drop")
    if args.target_grad and args.model != "ad-e2e-jepa":
        sys.exit(f"error: --target-grad conflicts with --model {args.model}: only ad-e2e-jepa has a stop-gradient "
                 f"on its targets (lewm has none, jepa-wm / dino-wm targets are frozen features)")
    if args.rank_weight < 0 or (args.rank_weight > 0 and not args.rollout):
        sys.exit(f"error: --rank-weight {args.rank_weight}: the ranking term is a rollout-phase loss >= 0; "
                 f"add --rollout (or drop the flag)")
    if args.rank_weight > 0 and (args.rank_negatives < 1 or args.rank_temp <= 0 or
                                 not 0 <= args.rank_hard <= args.rank_negatives or not 1 <= args.rank_horizon <= F
                                 or args.rank_every < 1 or (args.rank_final and args.rank_horizon != F)):
        sys.exit(f"error: --rank-negatives {args.rank_negatives} must be >= 1, --rank-hard {args.rank_hard} between 0 "
                 f"and it, --rank-temp {args.rank_temp} > 0, --rank-horizon {args.rank_horizon} in 1..{F} and "
                 f"--rank-every {args.rank_every} >= 1 (--rank-final ranks at k = {F}: drop --rank-horizon with it)")
    if args.rank_hard_yaw < 0:
        sys.exit(f"error: --rank-hard-yaw {args.rank_hard_yaw} is the hard negatives' largest heading offset per "
                 f"step: give a value >= 0 (rad; 0 scales the path in length alone)")
    if args.rank_hard_yaw != RANK_HARD_YAW and args.rank_hard == 0:
        sys.exit("error: --rank-hard-yaw perturbs the hard negatives, and this run has none: add --rank-hard N "
                 "(N of the --rank-negatives) or drop the flag")
    if not 0.0 <= args.mirror <= 1.0:
        sys.exit(f"error: --mirror {args.mirror} is the fraction of mirrored training samples: give 0..1")
    if args.batch_size is None:
        args.batch_size = default_batch(args.rollout, args.warm_steps, args.init)
    if args.rank_weight > 0 and args.rank_negatives - args.rank_hard >= args.batch_size // world:
        sys.exit(f"error: {args.rank_negatives - args.rank_hard} in-batch negatives (--rank-negatives minus "
                 f"--rank-hard) need a larger batch: they are other samples of each process's batch of "
                 f"{args.batch_size // world}; lower them, raise --batch-size, or turn the term off (--rank-weight 0)")
    # The rollout recipe on a CPU budget: W single-step steps at batch B (exactly `python train.py
    # --max-steps W --batch-size B` with --warm-steps W --warm-batch-size B; by default 12000 x 16),
    # then a fresh optimizer and LR schedule for the rollout phase (--max-steps, --lr,
    # --batch-size). Measured: in the same ~20 min it plans far better than the rollout loss from
    # scratch (README Findings). --init (another run's weights) replaces it.
    if args.warm_steps is not None and args.warm_steps < 0:
        sys.exit(f"error: --warm-steps {args.warm_steps} must be >= 0")
    if args.warm_steps and not args.rollout:
        sys.exit("error: --warm-steps is the single-step phase before --rollout's: add --rollout or drop it")
    if args.warm_steps and args.init:
        sys.exit("error: --warm-steps and --init conflict: --init already starts from trained weights "
                 "(pass --warm-steps 0)")
    if args.warm_batch_size is not None and not (args.rollout and args.warm_steps != 0 and not args.init):
        sys.exit("error: --warm-batch-size is the batch of --rollout's single-step warm start, which this run "
                 "does not have (no --rollout, --warm-steps 0 or --init): drop it, or set --batch-size instead")
    warm = 0 if (not args.rollout or args.init) else (DEFAULT_WARM_STEPS if args.warm_steps is None else args.warm_steps)
    # The warm start's batch; a run without one records 64, the value every checkpoint made before
    # the forty-fifth session holds (unused there), so that --resume still accepts those.
    wb = (DEFAULT_WARM_BATCH if args.warm_batch_size is None else args.warm_batch_size) if warm else DEFAULT_BATCH
    cfg = dict(model=args.model, rollout=args.rollout, sigreg_weight=0.0 if args.no_sigreg else args.sigreg_weight,
               batch_size=args.batch_size,
               max_steps=args.max_steps or ((500 if warm else 1000) if args.rollout else DEFAULT_STEPS),
               lr=args.lr or (3e-4 if warm else peak_lr(args.batch_size)), warmup_steps=args.warmup_steps,
               weight_decay=args.weight_decay, grad_clip=args.grad_clip, seed=args.seed,
               sigreg_directions=args.sigreg_directions, counterfactual=args.counterfactual,
               target_grad=args.target_grad, encoder=args.encoder, init=args.init, warm_steps=warm,
               rank_weight=args.rank_weight, rank_negatives=args.rank_negatives, rank_temp=args.rank_temp,
               rank_hard=args.rank_hard, rank_hard_yaw=args.rank_hard_yaw, rank_horizon=args.rank_horizon,
               rank_every=args.rank_every, rank_final=args.rank_final, mirror=args.mirror,
               warm_batch_size=wb)
    # The warm-start phase's settings: `python train.py --batch-size B --max-steps warm`'s
    # (no-op when warm_steps = 0).
    cfg_warm = dict(cfg, rollout=False, batch_size=wb, max_steps=warm, lr=peak_lr(wb), warmup_steps=100)
    # every phase's batch splits evenly over the processes, and SIGReg compares each group's batch
    # of samples with a Gaussian (sigreg.py): it needs at least 2 on every process, the rest 1
    least = 2 if args.model in ("ad-e2e-jepa", "lewm") and cfg["sigreg_weight"] > 0 else 1
    for flag, b in (("--batch-size", args.batch_size),) + ((("--warm-batch-size", wb),) if warm else ()):
        if b % world or b // world < least:
            need = f"at least {least}" + (f" per process, and a multiple of the {world} processes" if world > 1 else "")
            sys.exit(f"error: {flag} {b} must be {need}" + (" (SIGReg's statistic needs 2 samples)" if least == 2
                     else "") + f": pass {flag} {max(least * world, b - b % world)} or larger")
    # the default name says what differs from the default of its kind (-norank: --rollout with the
    # paper's loss alone, so that it lands beside the default's run instead of on it)
    norank = args.rollout and args.model == "ad-e2e-jepa" and args.rank_weight == 0
    run = args.name or (args.model + ("-rollout" if args.rollout else "") + ("-norank" if norank else "")
                        + ("-nosigreg" if args.no_sigreg else "") + ("-cf" if args.counterfactual else ""))
    run_dir = os.path.join(args.out, run)
    ckpt_path = os.path.join(run_dir, "ckpt.pt")
    torch.manual_seed(args.seed + rank)
    torch.set_num_threads(max(1, torch.get_num_threads()))

    # --- data ------------------------------------------------------------------------------
    # The default folders are built (or rebuilt when the generator's settings changed); a
    # dataset given with --data is used as it is (it may come from another generator).
    dcfg = D.DataConfig.tiny() if args.tiny_data else D.DataConfig()
    if args.tiny_data and args.data == "data/toy":
        args.data = "data/tiny"
    try:
        if master and (args.data in ("data/toy", "data/tiny") or not os.path.exists(args.data)):
            D.load_or_build(args.data, dcfg)
        if ddp:
            dist.barrier()                      # other ranks wait for rank 0 to build the data
        # Only lewm reads frames in training; the others read the frozen encoder's features, so
        # their frames are decoded only if the feature cache misses (encode_frames).
        train_ds, val_ds = (D.Dataset(args.data, sp, load_frames=args.model == "lewm") for sp in ("train", "val"))
    except D.DataError as e:
        sys.exit(f"error: {e}")
    data_hash = train_ds.meta["settings_hash"]
    if args.counterfactual:
        # Mix the counterfactual windows (same history, another trajectory's rendered future)
        # into the training pool. Not in the paper: an ablated option (README "Counterfactuals").
        if not len(train_ds.cf_win):
            sys.exit(f"error: --counterfactual, but {args.data} has no counterfactual windows: build them with "
                     f"`python data.py --out {args.data} --counterfactual 0.5`")
        n_log = len(train_ds.win)
        train_ds.win = np.concatenate([train_ds.win, train_ds.cf_win])
        train_ds.actions = np.concatenate([train_ds.actions, train_ds.cf_actions])
    T = K + 1 + F if args.rollout else K + 2                # frames per training window
    # The training samples: (window, offset) pairs, a sample being frames win[w, off:off+T].
    # A logged window is used from its start (logged windows already start at every frame of a
    # log). A counterfactual window with the single-step loss is used at every offset 0..F-1,
    # so each frame of its rendered future is a target once, from a context that is partly
    # counterfactual itself (the states a planner's rollout visits).
    def sample_pool(single_step):
        if not (args.counterfactual and single_step):
            return np.arange(len(train_ds)), np.zeros(len(train_ds), int)
        cf = np.arange(n_log, len(train_ds))
        return (np.concatenate([np.arange(n_log), np.repeat(cf, F)]),
                np.concatenate([np.zeros(n_log, int), np.tile(np.arange(F), len(cf))]))
    pool_w, pool_off = sample_pool(not args.rollout)
    print0(f"data {args.data} ({data_hash}): {len(pool_w)} train samples / {len(val_ds)} val windows, {T} frames each")

    # --- model -----------------------------------------------------------------------------
    H_img, W_img = train_ds.frame_shape[1:3]
    mcfg = ModelConfig(variant=args.model, img_h=H_img, img_w=W_img)
    arch = (("pred_depth", args.pred_depth), ("pred_dim", args.pred_dim), ("adaln_init", args.adaln_init),
            ("pred_residual", args.pred_residual or None))  # architecture flags; None = model.py's default
    for k, v in arch:
        if v is not None:
            setattr(mcfg, k, v)

    def saved_mcfg(saved, source):
        """A checkpoint's ModelConfig (--resume, --init): the architecture comes with its weights,
        so an architecture flag asking for another one is an error, not silently dropped."""
        m = ModelConfig(**saved)
        for k, v in arch:
            if v is not None and getattr(m, k) != v:
                sys.exit(f"error: {source} has {k}={getattr(m, k)!r} but --{k.replace('_', '-')} asks for {v!r}: "
                         f"the architecture comes with the checkpoint's weights; drop the flag")
        return m
    start_step, history, ckpt = 0, [], None
    if args.resume:
        if not os.path.exists(ckpt_path):
            sys.exit(f"error: --resume but no checkpoint at {ckpt_path}: drop --resume or pass the right --name/--out")
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        # The settings a continued run must share with the checkpoint; the value stands in for a
        # key that checkpoints made before it existed lack (the ranking term, --mirror: off).
        same = dict.fromkeys(("model", "rollout", "sigreg_weight", "batch_size", "max_steps", "lr", "seed", "encoder",
                              "init", "warm_steps"))
        same.update(rank_weight=0.0, rank_negatives=3, rank_hard=0, rank_hard_yaw=RANK_HARD_YAW, rank_temp=0.1,
                    rank_horizon=F, rank_every=1, rank_final=False, mirror=0.0, warm_batch_size=DEFAULT_BATCH)
        was = {k: ckpt["config"].get(k, old) for k, old in same.items()}
        # defaults that changed: a checkpoint made under an old one is continued with these flags
        old_defaults = ((dict(rank_weight=0.0), "--rank-weight 0: the paper's rollout loss alone, --rollout's "
                         "default until the ranking term became it"),
                        (dict(warm_steps=3000, warm_batch_size=DEFAULT_BATCH), "--warm-steps 3000 --warm-batch-size "
                         "64: --rollout's warm start until the forty-fifth session"),
                        (dict(warm_steps=8000, warm_batch_size=16), "--warm-steps 8000: --rollout's warm start in "
                         "the forty-fifth and forty-sixth sessions"),
                        (dict(rollout=True, batch_size=32), "--batch-size 32: --rollout's batch until the "
                         "forty-seventh session"))
        # every setting that differs at once, so one message names all the flags a run needs
        diff = [k for k in same if was[k] != cfg[k]]
        if diff:
            hint = "".join(f" ({flags})" for old, flags in old_defaults
                           if set(old) & set(diff) and all(was[j] == v for j, v in old.items()))
            sys.exit(f"error: --resume with {', '.join(f'{k}={cfg[k]!r}' for k in diff)} but the checkpoint was "
                     f"made with {', '.join(f'{k}={was[k]!r}' for k in diff)}: use the same flags{hint}, or a new "
                     f"--name")
        if ckpt["data_hash"] != data_hash:
            sys.exit(f"error: checkpoint was trained on data {ckpt['data_hash']}, {args.data} is {data_hash}")
        mcfg = saved_mcfg(ckpt["model_config"], f"--resume {ckpt_path}")
    init = None
    if args.init and ckpt is None:
        # Fine-tuning: every weight (encoder, projector, predictor, action statistics) from another
        # run; optimizer, step and LR schedule start afresh. The typical uses: a cheap single-step
        # model, then a short --rollout phase (README Findings); or a model trained on a smaller
        # dataset, continued on a larger one of the same world (same image size). The action
        # statistics always come from the --init checkpoint, not from --data: the weights were
        # trained to read actions normalized by them, so recomputing them would shift every input.
        if args.encoder:
            sys.exit("error: --init and --encoder conflict: the --init checkpoint already carries its encoder")
        try:
            init = torch.load(args.init, map_location="cpu", weights_only=False)
            init_model, init_mcfg, init_hash = init["config"]["model"], init["model_config"], init["data_hash"]
        except (OSError, KeyError, RuntimeError, EOFError) as e:
            sys.exit(f"error: cannot load --init {args.init} ({e.__class__.__name__}: {str(e)[:200]}); "
                     f"give the ckpt.pt of a train.py run")
        if init_model != args.model:
            sys.exit(f"error: --init {args.init} is a {init_model} model, this run is --model {args.model}: "
                     f"pass --model {init_model}")
        mcfg = saved_mcfg(init_mcfg, f"--init {args.init}")
        if (mcfg.img_h, mcfg.img_w) != (H_img, W_img):
            sys.exit(f"error: --init {args.init} was trained on {mcfg.img_h}x{mcfg.img_w} images, {args.data} has "
                     f"{H_img}x{W_img}: fine-tune on data rendered at the same size (data.py --height/--width)")
        if init_hash != data_hash:
            print0(f"note: --init {args.init} was trained on other data ({init_hash}); continuing on "
                   f"{args.data} ({data_hash}) with the init checkpoint's action statistics")
    model = WorldModel(mcfg).to(device)
    if args.encoder:
        # A pretrained encoder (pretrain.py) replaces the random one; it stays frozen. Its weights
        # are in every checkpoint's state dict, so plan.py and --resume need nothing else.
        if args.model != "ad-e2e-jepa":
            sys.exit(f"error: --encoder is for --model ad-e2e-jepa (got {args.model}); the baselines keep their encoders")
        try:
            enc_ckpt = torch.load(args.encoder, map_location="cpu", weights_only=False)
            model.encoder.load_state_dict(enc_ckpt["encoder"])
        except (OSError, KeyError, RuntimeError) as e:
            sys.exit(f"error: cannot load an encoder from {args.encoder} ({e.__class__.__name__}: {str(e)[:200]}); "
                     f"make one with `python pretrain.py` (same image size and encoder config)")
    # Actions are normalized by training-set statistics that travel with the checkpoint.
    acts = torch.from_numpy(train_ds.actions.reshape(-1, 3)).float()
    model.action_mean.copy_(acts.mean(0)); model.action_std.copy_(acts.std(0) + 1e-6)
    params = [p for p in model.parameters() if p.requires_grad]
    def make_optimizer():
        return adamw(params, cfg["lr"], cfg["weight_decay"])
    opt = make_optimizer()
    if init is not None:
        model.load_state_dict(init["model"])
        print0(f"initialized from {args.init} (step {init['step']})")
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start_step, history = ckpt["step"], ckpt["history"]
        print0(f"resumed {ckpt_path} at step {start_step}")
    raw_model = model
    sigreg = SIGReg(num_directions=args.sigreg_directions).to(device)
    objective = core = Objective(model, cfg, sigreg)  # core.cfg is switched per phase
    if args.compile:
        # The predictor alone is compiled, in place (nn.Module.compile keeps the state dict's keys,
        # so checkpoints load without --compile), as plan.py --compile does. Compiling the whole
        # objective does not work: its .item() logging and the ranking term's numpy pose check break
        # the graph, and torch 2.13 then fails replaying a view of the projected latents across the
        # break (a RuntimeError in aot_autograd's alias replay). The predictor is where the fusion
        # pays: its elementwise work (LayerNorm, AdaLN modulation, RoPE, GELU, gates) dominates at
        # the toy's width. It is called with several signatures (the single-step window; in the
        # rollout phase the teacher-forced batch, the rollout's calls with and without gradient,
        # the ranking term's shared-context calls with n_shared = 3..0), one graph each, so
        # dynamo's recompile limit (8) is raised. Measured on 2 CPU cores (README Training): the
        # single-step steps as fast as eager, the rollout-phase steps ~1.35x faster, after a
        # compile of minutes: about even over the default recipe on a CPU.
        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 32)
        model.predictor.compile()
    if ddp:
        objective = DDP(objective, device_ids=[int(os.environ["LOCAL_RANK"])] if device.startswith("cuda") else None)
    n_train = sum(p.numel() for p in params)
    print0(f"model {args.model}: {n_train / 1e6:.2f}M trainable parameters, device {device}, {world} process(es)")

    # --- the frozen encoder's features, computed once (it never changes) --------------------
    feats = {}
    if args.model != "lewm":
        t0 = time.time()
        cache = os.path.join(args.data, "cache")
        if ddp and not master:
            dist.barrier()                      # rank 0 computes and caches the features first
        try:                                    # a frame that does not decode is a DataError
            feats = {"train": encode_frames(raw_model, train_ds, device, cache),
                     "val": encode_frames(raw_model, val_ds, device, cache)}
            if args.mirror > 0:
                feats["train_flip"] = encode_frames(raw_model, train_ds, device, cache, mirror=True)
        except D.DataError as e:
            sys.exit(f"error: {e}")
        if ddp and master:
            dist.barrier()
        n_enc = train_ds.frame_shape[0] * (2 if args.mirror > 0 else 1) + val_ds.frame_shape[0]
        print0(f"encoded {n_enc} frames with the frozen encoder in {time.time() - t0:.1f}s")
    train_feats, val_feats, flip_feats = feats.get("train"), feats.get("val"), feats.get("train_flip")
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.startswith("cuda") else torch.autocast("cpu", enabled=False)

    # --- training loop ---------------------------------------------------------------------
    os.makedirs(run_dir, exist_ok=True) if master else None
    def phase_setup(warm_phase):
        """The settings of the phase a step belongs to: (cfg, frames per window, sample pool,
        per-rank batch, fixed validation batches)."""
        c = cfg_warm if warm_phase else cfg
        val_gen = np.random.default_rng(12345)
        return (c, K + 1 + F if c["rollout"] else K + 2, *sample_pool(not c["rollout"]),
                c["batch_size"] // world,
                [val_gen.integers(0, len(val_ds), size=c["batch_size"]) for _ in range(4)])

    def evaluate():
        """Loss on 4 fixed validation batches (each rank takes its slice of the global batch;
        SIGReg sees the global batch through its distributed path; the MSE is averaged)."""
        model.eval()
        losses = []
        with torch.no_grad(), autocast:
            for vi in val_idx:
                b = make_batch(val_ds, val_feats, vi[rank * local_bs:(rank + 1) * local_bs], T_p, device, args.model)
                losses.append(objective(b, torch.Generator(device=device).manual_seed(7))[1]["loss"])
        model.train()
        v = torch.tensor(float(np.mean(losses)))
        if ddp:
            dist.all_reduce(v); v /= world
        return v.item()

    def checkpoint(step):
        save_atomic({"model": raw_model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                     "config": cfg, "model_config": asdict(mcfg), "history": history, "data": args.data,
                     "data_hash": data_hash, "args": vars(args), "torch_rng": torch.get_rng_state()}, ckpt_path)

    model.train()
    t_last, last_good, stopped = time.time(), start_step, False
    total = warm + cfg["max_steps"]
    for step in range(start_step, total):
        # Phase: the single-step warm start (steps < warm), then the main phase, which starts
        # with a fresh optimizer and counts its own steps (s), so that its batches, SIGReg
        # directions and LR schedule are exactly those of a separate run started with --init
        # from the warm-start model (tested).
        if step == start_step or step == warm:
            c_p, T_p, pw, po, local_bs, val_idx = phase_setup(step < warm)
            core.cfg = c_p
            if step == warm and warm > 0:       # also when resuming from the checkpoint at step warm
                opt = make_optimizer()
        s = step - warm if step >= warm else step
        # Every step's randomness (batch, SIGReg directions) comes from generators seeded by
        # (seed, step): resuming reproduces an uninterrupted run exactly, and every DDP rank
        # draws the same global batch and directions (each rank then takes its slice).
        g = np.random.default_rng([cfg["seed"], s])
        pick = g.integers(0, len(pw), size=c_p["batch_size"])[rank * local_bs:(rank + 1) * local_bs]
        # --mirror: which samples are mirrored, drawn after the batch (and only with the flag, so
        # that runs without it draw exactly what they drew before it existed)
        flip = (g.random(c_p["batch_size"]) < cfg["mirror"])[rank * local_bs:(rank + 1) * local_bs] \
            if cfg["mirror"] > 0 else None
        batch = make_batch(train_ds, train_feats, pw[pick], T_p, device, args.model, po[pick], flip, flip_feats)
        step_gen = torch.Generator(device=device).manual_seed(cfg["seed"] * 1_000_003 + s)
        lr = lr_at(s, c_p)
        for group in opt.param_groups:
            group["lr"] = lr
        with autocast:
            # --rank-every N: the ranking term on the main phase's steps 0, N, 2N, ... only
            loss, terms = objective(batch, step_gen, with_rank=s % cfg["rank_every"] == 0)
        if not torch.isfinite(loss):
            bad = [k for k, v in terms.items() if not math.isfinite(v)]
            sys.exit(f"error: non-finite loss at step {step} (terms {bad}); the last good checkpoint "
                     f"{ckpt_path} (step {last_good}) is kept. Lower --lr or raise --warmup-steps.")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg["grad_clip"] > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg["grad_clip"])
        opt.step()
        rec = {"step": step + 1, "lr": lr, "phase": "warm" if step < warm else "main", **terms}
        if (step + 1) % args.log_interval == 0 or step == start_step:
            dt = (time.time() - t_last) / (args.log_interval if step > start_step else 1)
            t_last = time.time()
            print0(f"step {step + 1:5d} | " + " ".join(f"{k} {v:.4f}" for k, v in terms.items()) +
                   f" | lr {lr:.2e} | {dt * 1e3:.0f} ms/step {c_p['batch_size'] / dt:.0f} samples/s")
        if (step + 1) % args.eval_interval == 0 or step + 1 in (warm, total):
            rec["val_loss"] = evaluate()
            rec.update(latent_stats(raw_model, val_ds, val_feats, device, args.model))
            rec.update(action_ranking(raw_model, val_ds, val_feats, device, args.model))
            print0(f"  val loss {rec['val_loss']:.4f} (copy-last-frame mse {rec['copy_mse']:.4f}) | latent std "
                   f"{rec['z_std']:.3f} (min {rec['z_std_min']:.3f}) | effective rank {rec['eff_rank']:.1f} / {rec['dim']}"
                   f" | action ranking hit@1/5 {rec['act_hit1']:.0f}/{rec['act_hit5']:.0f} %")
        history.append(rec)
        stop_now = args.stop_at_step is not None and step + 1 == args.stop_at_step
        if master and ((step + 1) % args.eval_interval == 0 or step + 1 in (warm, total) or stop_now):
            checkpoint(step + 1)
            last_good = step + 1
        if stop_now:
            print0(f"stopping at step {step + 1} as asked (--stop-at-step); continue with --resume")
            stopped = True
            break
    if master:
        plot_curves(history, os.path.join(run_dir, "curves.png"))
        final = {k: v for k, v in history[-1].items()}
        final["wall_s"] = round(time.time() - t_start, 1)
        # train.json is written last and atomically, so its presence means the run finished:
        # reproduce.sh skips a run that has one and resumes a run that has only a checkpoint.
        # A run stopped by --stop-at-step has not finished, so it writes none.
        if not stopped:
            tmp = os.path.join(run_dir, "train.json.tmp")
            with open(tmp, "w") as fh:
                json.dump({"final": final, "config": cfg, "model_config": asdict(mcfg)}, fh, indent=1)
            os.replace(tmp, os.path.join(run_dir, "train.json"))
        print0(f"done in {time.time() - t_start:.0f}s: {ckpt_path}, curves {run_dir}/curves.png")
    if ddp:
        dist.destroy_process_group()
