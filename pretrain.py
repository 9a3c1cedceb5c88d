"""
pretrain.py -- optional LeJEPA-style self-supervised pretraining of the encoder on toy frames.

  python pretrain.py                                   # ~2.5 min on 2 cores -> out/encoder_lejepa/encoder.pt
  python train.py --encoder out/encoder_lejepa/encoder.pt

The paper freezes a DINOv3 ViT pretrained on web images. None can be downloaded here, so the
default encoder is a fixed-seed random ViT (model.py). This script is the toy's stand-in for
that pretraining, reusing sigreg.py: LeJEPA (Balestriero & LeCun, 2025). Every training frame
gives V augmented views (random resized crops: zoom and shift, left-right flips, brightness and
contrast); each view is embedded as e_v = Head(mean of Enc(view_v)'s patch tokens), and

    L = (1 - lam) * mean_v || e_v - mean_u e_u ||^2  +  lam * mean_v SIGReg({e_v}_batch)

with lam = 0.05: the views of one frame agree (prediction term: every view predicts the views'
mean), and SIGReg keeps the embeddings an isotropic Gaussian, so they cannot agree by collapsing.
No stop-gradient, no teacher. Only the encoder is kept; the head is thrown away, as in LeJEPA.
Whether it helps planning is measured in the README (Findings); the random encoder stays the
default unless it does (it did not: README "Findings").
"""
import argparse
import math
import os
import sys
import time
from dataclasses import asdict

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F_

import data as D
from model import ModelConfig, WorldModel
from sigreg import SIGReg


def crop_views(x, sx, sy, tx, ty):
    """A random resized crop is an affine resampling: output pixel (u, v) in [-1, 1]^2 reads the
    input at (sx u + tx, sy v + ty). |s| <= 1 zooms in, |t| <= 1 - |s| keeps the crop inside the
    frame, sx < 0 flips left-right. x (B, 3, H, W); sx, sy, tx, ty (B,) -> (B, 3, H, W)."""
    theta = torch.zeros(x.shape[0], 2, 3)
    theta[:, 0, 0], theta[:, 0, 2], theta[:, 1, 1], theta[:, 1, 2] = sx, tx, sy, ty
    grid = F_.affine_grid(theta, list(x.shape), align_corners=False)         # (B, H, W, 2)
    return F_.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def augment(x, gen, min_scale=0.45):
    """x (B, 3, H, W) float in [0, 1] -> one random view per image, same size: a crop of side
    fraction U(min_scale, 1) (mild aspect jitter) anywhere in the frame, flipped left-right half
    of the time, then brightness and contrast in [0.8, 1.2]."""
    B = x.shape[0]
    r = lambda *shape: torch.rand(*shape, generator=gen)
    s = min_scale + (1 - min_scale) * r(B)                                   # zoom (side fraction)
    sx, sy = (s * (0.95 + 0.1 * r(B))).clamp(max=1.0), s                   # mild aspect jitter
    tx, ty = (1 - sx) * (2 * r(B) - 1), (1 - sy) * (2 * r(B) - 1)
    flip = torch.where(r(B) < 0.5, -1.0, 1.0)
    v = crop_views(x, sx * flip, sy, tx, ty)
    bright, contrast = 0.8 + 0.4 * r(B, 1, 1, 1), 0.8 + 0.4 * r(B, 1, 1, 1)
    mean = v.mean(dim=(1, 2, 3), keepdim=True)
    return ((v - mean) * contrast + mean * bright).clamp(0, 1)


class Head(nn.Module):
    """LeJEPA's projector: pooled patch tokens (B, D) -> embedding (B, E); BatchNorm keeps the ViT's
    final LayerNorm from fighting SIGReg (as LeWM's projector)."""

    def __init__(self, D, E=64, hidden=512):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(D, hidden), nn.BatchNorm1d(hidden), nn.GELU(), nn.Linear(hidden, E))

    def forward(self, x):
        return self.net(x)


def lejepa_loss(e, sigreg, lam, generator):
    """e (V, B, E) embeddings of V views of B frames -> (loss, prediction term, SIGReg term)."""
    pred = (e - e.mean(0, keepdim=True)).pow(2).mean()        # every view predicts the views' mean
    reg = sigreg(e, generator=generator)                       # each view is its own group of B samples
    return (1 - lam) * pred + lam * reg, pred, reg


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="LeJEPA-style pretraining of the encoder on toy frames (optional).")
    ap.add_argument("--data", default="data/toy", help="dataset folder (built if it is the default and missing)")
    ap.add_argument("--out", default="out/encoder_lejepa", help="folder for encoder.pt")
    ap.add_argument("--steps", type=int, default=400, help="optimizer steps")
    ap.add_argument("--batch-size", type=int, default=32, help="frames per step (each gives --views views)")
    ap.add_argument("--views", type=int, default=2, help="augmented views per frame (V)")
    ap.add_argument("--lam", type=float, default=0.05, help="SIGReg weight lambda (LeJEPA: 0.05)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup-steps", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log-interval", type=int, default=50)
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda | mps")
    ap.add_argument("--dtype", default="bf16", choices=("bf16", "fp32"), help="autocast precision of the encoder")
    return ap.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.views < 2:
        sys.exit(f"error: --views {args.views}: LeJEPA needs at least 2 views per frame")
    if args.batch_size < 2:
        sys.exit(f"error: --batch-size {args.batch_size}: SIGReg needs at least 2 frames per batch")
    device = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        if args.data == "data/toy":
            D.load_or_build(args.data)
        frames = D.Dataset(args.data, "train").frames                       # (n, H, W, 3) uint8
    except D.DataError as e:
        sys.exit(f"error: {e}")
    torch.manual_seed(args.seed)
    # The same architecture and seeded init as the default frozen encoder: pretraining starts from it.
    cfg = ModelConfig(img_h=frames.shape[1], img_w=frames.shape[2])
    wm = WorldModel(cfg)
    enc = wm.encoder.to(device).train().requires_grad_(True)
    head = Head(cfg.enc_dim).to(device)
    sigreg = SIGReg(num_directions=256).to(device)
    params = list(enc.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.05, betas=(0.9, 0.95),
                            foreach=True)   # bit-equal to the per-tensor loop, faster on CPU (train.py)
    mean, std = wm.img_mean.to(device), wm.img_std.to(device)
    autocast = torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=args.dtype == "bf16")
    print(f"LeJEPA pretraining of the {sum(p.numel() for p in enc.parameters()) / 1e6:.2f}M-parameter encoder on "
          f"{len(frames)} frames: {args.steps} steps x {args.batch_size} frames x {args.views} views, {device}")
    history, t0, t_last = [], time.time(), time.time()
    for step in range(args.steps):
        # Per-step generators (batch, views, SIGReg directions) seeded by (seed, step): reproducible.
        g = torch.Generator().manual_seed(args.seed * 1_000_003 + step)
        idx = np.random.default_rng([args.seed, step]).integers(0, len(frames), size=args.batch_size)
        x = torch.from_numpy(frames[idx]).permute(0, 3, 1, 2).float() / 255  # (B, 3, H, W)
        views = torch.cat([augment(x, g) for _ in range(args.views)]).to(device)   # (V*B, 3, H, W)
        lr = args.lr * min(1.0, (step + 1) / args.warmup_steps) * (0.55 + 0.45 * math.cos(math.pi * step / args.steps))
        for group in opt.param_groups:
            group["lr"] = lr
        with autocast:
            _, patches = enc((views - mean) / std)                         # (V*B, Hp, Wp, D)
            e = head(patches.float().mean(dim=(1, 2)))                     # (V*B, E)
        e = e.float().view(args.views, args.batch_size, -1)                # (V, B, E)
        loss, pred, reg = lejepa_loss(e, sigreg, args.lam, g)
        if not torch.isfinite(loss):
            sys.exit(f"error: non-finite loss at step {step} (prediction {pred.item()}, SIGReg {reg.item()}); "
                     f"lower --lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        history.append(dict(step=step + 1, loss=loss.item(), pred=pred.item(), sigreg=reg.item(), lr=lr))
        if (step + 1) % args.log_interval == 0 or step == 0:
            dt = (time.time() - t_last) / (args.log_interval if step else 1)
            t_last = time.time()
            print(f"step {step + 1:4d} | loss {loss.item():.4f} pred {pred.item():.4f} sigreg {reg.item():.4f} | "
                  f"lr {lr:.2e} | {dt * 1e3:.0f} ms/step", flush=True)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "encoder.pt")
    state = {k: v.detach().cpu() for k, v in enc.state_dict().items()}
    tmp = path + ".tmp"
    torch.save({"encoder": state, "model_config": asdict(cfg), "history": history, "args": vars(args),
                "data": args.data}, tmp)
    os.replace(tmp, path)                   # atomic: a crash never leaves half a file
    print(f"done in {time.time() - t0:.0f}s: {path} (use it with `python train.py --encoder {path}`)")


if __name__ == "__main__":
    main()
