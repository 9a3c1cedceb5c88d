"""
transfer.py -- downstream imitation learning on top of the world model's projector (Sec. 3.4
"Downstream Transfer for Imitation Learning", Sec. 4.4 / Table 3, Appendix "Downstream Imitation
Learning"): does the projector that AD-E2E-JEPA learned by self-supervised world modeling help a
driving policy trained by imitation, compared with the same projector randomly initialized?

  python transfer.py --projector pretrained --ckpt out/ad-e2e-jepa/ckpt.pt
  python transfer.py --projector random     --ckpt out/ad-e2e-jepa/ckpt.pt
  python transfer.py --projector pretrained --seeds 3          # seeds 0, 1, 2: mean +- std
  python transfer.py --projector random --freeze-projector     # extra ablation: linear-probe style

The policy (the appendix's "simple ViT-based architecture" of Drive-JEPA, on our toy sizes):

  4 context frames I_{t-3..t}  --frozen ViT (cached)-->  s (B, 4, Hp, Wp, D) = (B, 4, 8, 16, 128)
     --projector (pretrained copy | random init)-->     z (B, 4, h, w, d)   = (B, 4, 2, 4, 32)
     + temporal embedding (one per frame) + patch position embedding (shared across frames)
     ++ command embedding, concatenated onto every token's features     -> (B, 32 tokens, d + c)
     --linear--> tokens (B, 32, W);  learned trajectory query q (1, W)
     --one cross-attention layer (q attends to the 32 tokens)--> (B, W)
     --MLP--> (B, 8, 3): the poses P_{t+1..t+8} = (x, y, theta) in the current ego frame.
  Loss: MSE on the poses, each coordinate divided by its training-set std (see pose_scale).

What is fine-tuned, and why it differs from the paper: the paper fully fine-tunes encoder +
projector + decoder. Here the encoder is a frozen random ViT (the same fixed-seed one the world
model was trained on, model.py), so its features are computed once and cached on disk exactly as
train.py does (train.encode_frames); fine-tuning it on 2 CPU cores would mean re-encoding 4 frames
per sample every step, about 100x the cost of everything else. We fine-tune the projector and the
decoder head, which is where the comparison lives: both arms see identical frozen features, the
same head initialization and the same batches (same --seed), and differ only in the projector's
starting weights. `--freeze-projector` also freezes the projector (an ablation the paper does not
run: how much do the pretrained weights give with no adaptation at all).

The policy is trained on the train split and scored on the test split (unseen maps) with
metrics.py, the same way plan.py scores the world model's zero-shot plans (plan.summarize: EPDMS
with every sub-metric, EPDMS-dagger, the final-pose errors; EC against the policy's own plan for
the scene 0.5 s earlier). Results go to out/transfer_<projector>/transfer.json with plan.py's keys.
"""
import argparse
import copy
import json
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F_

import data as D
import metrics as M
import plan as P
import train as T_
from model import VARIANT_TABLE, VARIANTS, WorldModel

K, F = D.K, D.F
TABLE_KEYS = M.KEYS                    # the sub-metrics in Table 3's column order


# -----------------------------------------------------------------------------------------
# Loading the world model: only its frozen encoder and its projector are used (the predictor is
# discarded, as the paper does).

def load_world_model(path):
    """-> (WorldModel, ckpt dict). SystemExit with a hint for a missing file or a variant that
    has no patch projector to transfer."""
    if not os.path.exists(path):
        raise SystemExit(f"error: checkpoint {path} does not exist: train one with "
                         f"`python train.py` (AD-E2E-JEPA) or fix --ckpt")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or not {"model", "model_config"} <= ckpt.keys():
        raise SystemExit(f"error: {path} is not a train.py checkpoint (a dict with 'model' and 'model_config'); "
                         f"pass out/<run>/ckpt.pt")
    variant = ckpt["model_config"].get("variant")
    with_conv = [v for v in VARIANTS if VARIANT_TABLE[v]["projector"] == "conv"]
    if variant not in with_conv:
        raise SystemExit(
            f"error: {path} is a {variant!r} checkpoint, which has no patch projector to transfer. Only "
            f"{', '.join(with_conv)} has one (jepa-wm and dino-wm predict the dense encoder patches directly; "
            f"lewm's MLP projector maps the CLS token of an encoder trained from scratch). "
            f"Pass an AD-E2E-JEPA checkpoint: `python train.py --model ad-e2e-jepa`")
    try:
        model = WorldModel.from_checkpoint(ckpt)       # strict: every shape must match model_config
    except ValueError as e:
        D_ = ckpt["model_config"].get("enc_dim", "D")
        raise SystemExit(f"error: {path} does not load as a {variant!r} world model: {e}\n---> HINT: its model_config "
                         f"expects the projector Conv2d({D_}, {D_}/2, kernel 2, stride 2) -> GELU -> Conv2d({D_}/2, "
                         f"{D_}/4, kernel 2, stride 2); re-train the checkpoint with this version of model.py")
    return model.eval(), ckpt


def make_projector(world_model, kind, seed):
    """A trainable copy of the world model's projector: its pretrained weights ('pretrained') or
    the same architecture re-initialized with PyTorch's default init ('random', seeded by seed,
    from its own RNG stream so the head's init does not depend on the projector choice)."""
    proj = copy.deepcopy(world_model.projector).train().requires_grad_(True)
    if kind == "random":
        with torch.random.fork_rng():
            torch.manual_seed(10_000 + seed)
            for m in proj.modules():
                if hasattr(m, "reset_parameters"):
                    m.reset_parameters()       # Conv2d: Kaiming-uniform, as a fresh WorldModel has
    elif kind != "pretrained":
        raise ValueError(f"projector must be 'pretrained' or 'random', got {kind!r}")
    return proj


# -----------------------------------------------------------------------------------------
# The policy

class ImitationPolicy(nn.Module):
    """Projector + trajectory decoder (the appendix's architecture, see the file docstring).

    forward: s (B, T, Hp, Wp, D) frozen encoder features of the T = K+1 context frames,
             command (B,) int in {0 left, 1 straight, 2 right}
          -> (B, F, 3) future poses divided by pose_std (multiply by it for meters / radians).
    """

    def __init__(self, projector, frames, latent_grid, latent_dim, width=128, heads=4, cmd_dim=16,
                 n_future=F, mlp_ratio=4.0):
        super().__init__()
        (h, w), d = latent_grid, latent_dim
        self.projector = projector
        self.heads, self.n_future = heads, n_future
        self.time_embed = nn.Parameter(torch.zeros(frames, 1, d))      # one vector per context frame
        self.pos_embed = nn.Parameter(torch.zeros(1, h * w, d))        # one per patch, shared by all frames
        # The paper: "the encoded driving command is concatenated with the projected patch embeddings".
        # We read that literally: the command's embedding is appended to the features of EVERY token,
        # so keys and values both know the command (rather than adding it as one extra token).
        self.command_embed = nn.Embedding(3, cmd_dim)
        self.in_proj = nn.Linear(d + cmd_dim, width)
        self.query = nn.Parameter(torch.zeros(1, 1, width))            # the learned trajectory query
        self.norm_q, self.norm_kv = nn.LayerNorm(width), nn.LayerNorm(width)
        self.q, self.kv, self.attn_out = nn.Linear(width, width), nn.Linear(width, 2 * width), nn.Linear(width, width)
        hidden = int(width * mlp_ratio)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, n_future * 3))
        self.initialize_weights()

    def initialize_weights(self):
        # Only the head is initialized here: the projector arrives pretrained or already randomized.
        # Xavier linears and 0.02 embeddings, as model.py. The output layer starts at zero weight and
        # is then given the mean trajectory as its bias (set_mean_trajectory), so step 0 predicts the
        # average training trajectory and the loss starts at the "blind" baseline, not above it.
        for name, m in self.named_modules():
            if name.startswith("projector"):
                continue
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Embedding):
                nn.init.normal_(m.weight, std=0.02)
        for p in (self.time_embed, self.pos_embed, self.query):
            nn.init.trunc_normal_(p, std=0.02)
        nn.init.zeros_(self.mlp[-1].weight)

    @torch.no_grad()
    def set_mean_trajectory(self, mean_norm):
        """mean_norm (F, 3): the training-set mean of the normalized future poses."""
        self.mlp[-1].bias.copy_(torch.as_tensor(mean_norm, dtype=torch.float32).flatten())

    def forward(self, s, command):
        B, T, Hp, Wp, D = s.shape                               # batch, frames, encoder grid, encoder dim
        # Eq. 7, frame by frame: z = Proj(s). Conv2d wants channels first.
        x = s.flatten(0, 1).permute(0, 3, 1, 2)                 # (B*T, D, Hp, Wp)
        z = self.projector(x)                                   # (B*T, d, h, w)
        z = z.flatten(2).transpose(1, 2).unflatten(0, (B, T))   # (B, T, h*w, d)
        z = z + self.time_embed[:T] + self.pos_embed            # (B, T, h*w, d): which frame, which patch
        z = z.flatten(1, 2)                                     # (B, L, d), L = T*h*w tokens, frame-major
        c = self.command_embed(command)                         # (B, c)
        x = torch.cat([z, c[:, None].expand(-1, z.shape[1], -1)], dim=-1)   # (B, L, d + c)
        x = self.in_proj(x)                                     # (B, L, W)
        # One cross-attention layer: softmax(q K^T / sqrt(W/heads)) V, q = the trajectory query.
        W, H = x.shape[-1], self.heads
        q = self.q(self.norm_q(self.query)).expand(B, -1, -1)   # (B, 1, W)
        k, v = self.kv(self.norm_kv(x)).chunk(2, dim=-1)        # (B, L, W) each
        split = lambda t: t.unflatten(-1, (H, W // H)).transpose(1, 2)     # (B, L, W) -> (B, H, L, W/H)
        a = F_.scaled_dot_product_attention(split(q), split(k), split(v))  # (B, H, 1, W/H)
        y = self.query + self.attn_out(a.transpose(1, 2).flatten(2))       # (B, 1, W), residual on the query
        out = self.mlp(self.norm_mlp(y[:, 0]))                  # (B, F*3)
        return out.view(B, self.n_future, 3)                    # (B, F, 3) normalized poses


# -----------------------------------------------------------------------------------------
# Data helpers

def pose_scale(ds):
    """Per-coordinate std of the future poses P_{t+1..t+F} of a (training) split: (3,) for
    (x, y, theta). Dividing by it puts meters and radians on the same footing in the MSE: without
    it x (tens of meters) dominates and the heading, which drives DAC/LK/EC, is barely learned.
    The targets are not centered (a pose of 0 stays 0); the output bias learns the mean."""
    fut = ds.poses[:, K + 1:].reshape(-1, 3)                    # (S*F, 3)
    return np.maximum(fut.std(0), 1e-3)


def get_batch(ds, feats, idx, pose_std, device):
    """Windows idx (B,) -> s (B, K+1, Hp, Wp, D) features, command (B,), target (B, F, 3) normalized."""
    fr = torch.from_numpy(ds.win[idx, :K + 1])                  # (B, K+1) context frame indices t-K..t
    s = feats[fr]                                               # (B, K+1, Hp, Wp, D)
    cmd = torch.from_numpy(ds.command[idx]).long()             # (B,)
    tgt = torch.from_numpy(ds.poses[idx, K + 1:] / pose_std).float()   # (B, F, 3)
    return s.to(device), cmd.to(device), tgt.to(device)


@torch.no_grad()
def predict(policy, ds, feats, pose_std, device, batch=256):
    """-> plans (S, F, 3) in meters / radians for every window of ds, and the normalized MSE."""
    policy.eval()
    plans, se = [], 0.0
    for i in range(0, len(ds), batch):
        idx = np.arange(i, min(i + batch, len(ds)))
        s, cmd, tgt = get_batch(ds, feats, idx, pose_std, device)
        out = policy(s, cmd)                                    # (b, F, 3) normalized
        se += F_.mse_loss(out, tgt, reduction="sum").item()
        plans.append(out.cpu().double().numpy() * pose_std)    # (b, F, 3) back to meters / radians
    policy.train()
    return np.concatenate(plans), se / (len(ds) * F * 3)


def fit(policy, train_ds, train_feats, pose_std, cfg, device, val=None, log=print):
    """The training loop: AdamW, warm-up + cosine (train.lr_at), MSE on normalized poses.
    Batches come from np.random.default_rng([seed, step]) as in train.py, so a seed fixes the run.
    val: optional (val_ds, val_feats) scored every cfg['eval_interval'] steps. -> history list."""
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = T_.adamw(params, cfg["lr"], cfg["weight_decay"])
    history, t_last, run_loss = [], time.time(), []
    policy.train()
    for step in range(cfg["max_steps"]):
        g = np.random.default_rng([cfg["seed"], step])
        idx = g.integers(0, len(train_ds), size=cfg["batch_size"])
        s, cmd, tgt = get_batch(train_ds, train_feats, idx, pose_std, device)
        lr = T_.lr_at(step, cfg)
        for group in opt.param_groups:
            group["lr"] = lr
        loss = F_.mse_loss(policy(s, cmd), tgt)                 # MSE on (x/sx, y/sy, theta/stheta)
        if not torch.isfinite(loss):
            raise SystemExit(f"error: non-finite loss at step {step}; lower --lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg["grad_clip"] > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg["grad_clip"])
        opt.step()
        run_loss.append(loss.item())
        rec = {"step": step + 1, "lr": lr, "loss": loss.item()}
        last = step + 1 == cfg["max_steps"]
        if (step + 1) % cfg["log_interval"] == 0 or last:
            dt = (time.time() - t_last) / len(run_loss)
            msg = f"  step {step + 1:5d} | loss {np.mean(run_loss):.4f} | lr {lr:.2e} | {dt * 1e3:.0f} ms/step"
            if val is not None and ((step + 1) % cfg["eval_interval"] == 0 or last):
                rec["val_loss"] = predict(policy, *val, pose_std, device)[1]
                msg += f" | val loss {rec['val_loss']:.4f}"
            log(msg)
            t_last, run_loss = time.time(), []
        history.append(rec)
    return history


# -----------------------------------------------------------------------------------------
# Report

def table(rows, title):
    """rows [(name, results dict, std dict or None)] in the layout of the paper's Table 3."""
    print(f"\n{title}")
    print(f"{'method':40s} " + " ".join(f"{k.upper():>5s}" for k in TABLE_KEYS) +
          f" {'EPDMS':>6s} | {'EPDMS+':>6s} {'FDE':>5s} {'dx':>5s} {'dy':>5s} {'dth':>5s}")
    fmt = lambda r, k, w, p: f"{r[k]:{w}.{p}f}" if r.get(k) is not None else " " * (w - 1) + "-"
    for name, r, sd in rows:
        print(f"{name:40s} " + " ".join(fmt(r, k, 5, 1) for k in TABLE_KEYS) + f" {fmt(r, 'epdms', 6, 1)} | "
              f"{fmt(r, 'epdms_dagger', 6, 1)} {fmt(r, 'fde', 5, 2)} {fmt(r, 'dx', 5, 2)} {fmt(r, 'dy', 5, 2)} "
              f"{fmt(r, 'dtheta_deg', 5, 1)}")
        if sd:
            print(f"{'  +- std over seeds':40s} " + " ".join(fmt(sd, k, 5, 1) for k in TABLE_KEYS) +
                  f" {fmt(sd, 'epdms', 6, 1)} | {fmt(sd, 'epdms_dagger', 6, 1)} {fmt(sd, 'fde', 5, 2)} "
                  f"{fmt(sd, 'dx', 5, 2)} {fmt(sd, 'dy', 5, 2)} {fmt(sd, 'dtheta_deg', 5, 1)}")


def mean_std(results):
    """Per-key mean and std (ddof=0) over a list of summarize() dicts; None stays None."""
    mean, std = {}, {}
    for k, v in results[0].items():
        vals = [r[k] for r in results]
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in vals):
            mean[k], std[k] = float(np.mean(vals)), float(np.std(vals))
        else:
            mean[k] = v if all(x == v for x in vals) else None
    return mean, std


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Imitation learning on the frozen encoder with the world model's "
                                             "pretrained projector vs a random one (Table 3).")
    ap.add_argument("--projector", required=True, choices=("pretrained", "random"),
                    help="start from the checkpoint's projector weights, or re-initialize the same architecture")
    ap.add_argument("--ckpt", default=None, help="AD-E2E-JEPA checkpoint (default: the most recent out/*/ckpt.pt); "
                                                 "needed by 'random' too, for the encoder and projector shapes")
    ap.add_argument("--data", default=None, help="dataset folder (default: the one the checkpoint was trained on)")
    ap.add_argument("--freeze-projector", action="store_true", help="ablation: train the decoder head only")
    # 3000 x 128 = 384,000 samples: 24 epochs of the 24-map data's 15,840 train windows (Table 3), 8 of the
    # default 72-map data's 47,520 (the paper trains 30 epochs). Measured on the shared 2-core CPU box,
    # one thread: ~80-95 ms/step, ~5 min per seed with the evaluation.
    ap.add_argument("--steps", type=int, default=3000, help="optimizer steps per seed")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (AdamW)")
    ap.add_argument("--warmup-steps", type=int, default=100)
    ap.add_argument("--weight-decay", type=float, default=0.05)
    ap.add_argument("--grad-clip", type=float, default=1.0)
    ap.add_argument("--width", type=int, default=128, help="decoder width W (tokens, query, cross-attention)")
    ap.add_argument("--heads", type=int, default=4, help="cross-attention heads")
    ap.add_argument("--seed", type=int, default=0, help="first seed (head init, projector init, batches)")
    ap.add_argument("--seeds", type=int, default=1, help="run seeds seed .. seed+N-1 and report mean +- std")
    ap.add_argument("--split", default="test", help="evaluation split: test | val")
    ap.add_argument("--log-interval", type=int, default=250)
    ap.add_argument("--eval-interval", type=int, default=1000, help="steps between validation losses")
    ap.add_argument("--out", default=None, help="output folder (default out/transfer_<projector>[_frozen])")
    ap.add_argument("--json", default=None, help="results path (default <out>/transfer.json)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda | mps")
    return ap.parse_args(argv)


# -----------------------------------------------------------------------------------------
if __name__ == "__main__":
    args = parse_args()
    t_start = time.time()
    device = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    if args.seeds < 1 or args.steps < 1 or args.batch_size < 1:
        sys.exit("error: --seeds, --steps and --batch-size must be >= 1")
    if args.width % args.heads:
        sys.exit(f"error: --width {args.width} must be divisible by --heads {args.heads}")

    # --- the world model: frozen encoder + projector ----------------------------------------
    try:
        ckpt_path = args.ckpt or P.find_latest_ckpt()
    except FileNotFoundError as e:
        sys.exit(f"error: {e}")
    wm, ckpt = load_world_model(ckpt_path)
    wm = wm.to(device)
    mcfg = wm.cfg

    # --- data ---------------------------------------------------------------------------------
    data_dir = args.data or ckpt["data"]
    try:
        # The policy reads the frozen encoder's features; frames are decoded only if their cache misses.
        train_ds, val_ds, eval_ds = (D.Dataset(data_dir, sp, load_frames=False) for sp in ("train", "val", args.split))
    except D.DataError as e:
        sys.exit(f"error: {e}")
    if train_ds.frame_shape[1:3] != (mcfg.img_h, mcfg.img_w):
        sys.exit(f"error: {data_dir} has {train_ds.frame_shape[1]}x{train_ds.frame_shape[2]} frames but the "
                 f"checkpoint's encoder expects {mcfg.img_h}x{mcfg.img_w}: pass the dataset it was trained on (--data)")
    if train_ds.meta["settings_hash"] != ckpt["data_hash"]:
        print(f"note: training on {data_dir} ({train_ds.meta['settings_hash']}); the world model was trained on "
              f"{ckpt['data']} ({ckpt['data_hash']})")
    pose_std = pose_scale(train_ds)                             # (3,)
    mean_norm = (train_ds.poses[:, K + 1:] / pose_std).mean(0)  # (F, 3) the output layer's initial bias
    print(f"transfer: {args.projector} projector{' (frozen)' if args.freeze_projector else ''} from {ckpt_path}; "
          f"data {data_dir}: {len(train_ds)} train / {len(eval_ds)} {args.split} windows; device {device}")
    print(f"pose std (x, y, theta) = ({pose_std[0]:.2f} m, {pose_std[1]:.2f} m, {pose_std[2]:.3f} rad)")

    # --- the frozen encoder's features, once (cached under <data>/cache, shared with train.py) --
    t0 = time.time()
    cache = os.path.join(data_dir, "cache")
    try:                                        # a frame that does not decode is a DataError
        feats = {sp: T_.encode_frames(wm, ds, device, cache)
                 for sp, ds in (("train", train_ds), ("val", val_ds), (args.split, eval_ds))}
    except D.DataError as e:
        sys.exit(f"error: {e}")
    print(f"encoder features in {time.time() - t0:.1f}s (cache {cache})")

    # --- one run per seed ------------------------------------------------------------------------
    out_dir = args.out or os.path.join("out", f"transfer_{args.projector}" + ("_frozen" if args.freeze_projector else ""))
    os.makedirs(out_dir, exist_ok=True)
    eval_idx = np.arange(len(eval_ds))
    per_seed = []
    for seed in range(args.seed, args.seed + args.seeds):
        t_seed = time.time()
        cfg = dict(seed=seed, max_steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                   warmup_steps=args.warmup_steps, weight_decay=args.weight_decay, grad_clip=args.grad_clip,
                   log_interval=args.log_interval, eval_interval=args.eval_interval)
        projector = make_projector(wm, args.projector, seed)
        if args.freeze_projector:
            projector.requires_grad_(False)
        torch.manual_seed(seed)                                 # the head's init: same for both projectors
        policy = ImitationPolicy(projector, mcfg.frames, mcfg.latent_grid, mcfg.latent_dim,
                                 width=args.width, heads=args.heads).to(device)
        policy.set_mean_trajectory(mean_norm)
        n_train = sum(p.numel() for p in policy.parameters() if p.requires_grad)
        print(f"\nseed {seed}: {n_train / 1e3:.1f}k trainable parameters "
              f"(projector {sum(p.numel() for p in projector.parameters()) / 1e3:.1f}k"
              f"{', frozen' if args.freeze_projector else ''})")
        history = fit(policy, train_ds, feats["train"], pose_std, cfg, device, val=(val_ds, feats["val"]))
        train_s = time.time() - t_seed
        plans, eval_loss = predict(policy, eval_ds, feats[args.split], pose_std, device)
        # Per-scene latency of the policy (batch 1), the counterpart of plan.py's planning time.
        times = []
        with torch.no_grad():
            policy.eval()
            for i in eval_idx[:22]:
                s, cmd, _ = get_batch(eval_ds, feats[args.split], np.array([i]), pose_std, device)
                t1 = time.perf_counter()
                policy(s, cmd)
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                times.append(time.perf_counter() - t1)
        res = P.summarize(eval_ds, eval_idx, {i: plans[i] for i in eval_idx}, times=times[2:])
        res.update(seed=seed, eval_loss=eval_loss, final_train_loss=float(np.mean([h["loss"] for h in history[-50:]])),
                   train_s=round(train_s, 1))
        per_seed.append(res)
        T_.save_atomic({"policy": policy.state_dict(), "pose_std": pose_std, "args": vars(args), "seed": seed,
                        "ckpt": ckpt_path, "model_config": ckpt["model_config"]},
                       os.path.join(out_dir, f"policy_seed{seed}.pt"))
        print(f"seed {seed}: {args.split} EPDMS {res['epdms']:.1f}, FDE {res['fde']:.2f} m, "
              f"{args.split} loss {eval_loss:.4f} (train {train_s:.0f}s)")

    # --- a reference row: the mean training trajectory for each command (no images at all) -----
    cmd_mean = np.stack([train_ds.poses[train_ds.command == c, K + 1:].mean(0) if (train_ds.command == c).any()
                         else train_ds.poses[:, K + 1:].mean(0) for c in range(3)])     # (3, F, 3)
    blind = P.summarize(eval_ds, eval_idx, {i: cmd_mean[eval_ds.command[i]] for i in eval_idx})

    # --- report ------------------------------------------------------------------------------
    mean, std = mean_std([{k: v for k, v in r.items() if k != "seed"} for r in per_seed])
    name = f"frozen enc. + {'pretrained' if args.projector == 'pretrained' else 'rand.'} proj." + \
           (" (frozen)" if args.freeze_projector else "")
    rows = [(f"  seed {r['seed']}", r, None) for r in per_seed] if args.seeds > 1 else []
    rows += [(name + (f" ({args.seeds} seeds)" if args.seeds > 1 else ""), mean, std if args.seeds > 1 else None),
             ("command-mean trajectory (blind)", blind, None)]
    table(rows, f"imitation learning, {args.split} split ({len(eval_ds)} scenes), {args.steps} steps x "
                f"{args.batch_size}, {device}; Table 3 layout")
    results = dict(mean)
    results.update(model=mcfg.variant, projector=args.projector, freeze_projector=args.freeze_projector,
                   ckpt=ckpt_path, data=data_dir, split=args.split, device=device, steps=args.steps,
                   batch_size=args.batch_size, lr=args.lr, seeds=list(range(args.seed, args.seed + args.seeds)),
                   per_seed=per_seed, baselines={"command-mean trajectory": blind},
                   pose_std=pose_std.tolist(), wall_s=round(time.time() - t_start, 1))
    if args.seeds > 1:
        results["std"] = std
    path = args.json or os.path.join(out_dir, "transfer.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(tmp, path)                                       # atomic: never half a file
    print(f"\nwrote {path} ({time.time() - t_start:.0f}s)")
