"""
The world models of ad-e2e-jepa: a frozen ViT encoder, a projector, and an action-conditioned
predictor, in the four variants the paper compares (Table 1).

  ad-e2e-jepa  frozen ViT -> conv projector (16x fewer patches, 4x smaller dim) -> AdaLN-RoPE predictor
  jepa-wm      frozen ViT -> (no projector, dense patches)                      -> AdaLN-RoPE predictor
  dino-wm      frozen ViT -> (no projector, dense patches)                      -> ViT predictor, action concatenated
  lewm         ViT trained from scratch -> CLS -> MLP+BatchNorm projector       -> AdaLN-zero predictor, 1 token/frame

Paper: paper/ad-e2e-jepa.tex, Section "Method" (Eqs. 3-10, numbered as LaTeX prints them) and the
Appendix "Rollout Setting" (Eqs. 19-22, implemented by `WorldModel.rollout`, and for planning by
`WorldModel.plan_rollout`: the same numbers with the work the frame-causal mask makes redundant left
out). The losses (Eqs. 9-12) live in train.py and sigreg.py; planning (Eqs. 13-14) in plan.py.

Shapes used throughout: B batch, T frames in the window (T <= cfg.frames = K+1), (Hp, Wp) the
encoder's patch grid, (h, w) the latent grid the predictor sees, D enc_dim, d latent dim.

Run `python model.py` to print parameter counts, token grids and predictor FLOPs per variant.
"""
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

# -----------------------------------------------------------------------------
# The four variants differ in three choices only; everything else is shared code.
VARIANT_TABLE = {
    #               encoder trained?        projector               predictor
    "ad-e2e-jepa": dict(train_encoder=False, projector="conv",   predictor="adaln"),
    "jepa-wm":     dict(train_encoder=False, projector=None,     predictor="adaln"),
    "dino-wm":     dict(train_encoder=False, projector=None,     predictor="vit"),
    "lewm":        dict(train_encoder=True,  projector="mlp-bn", predictor="adaln"),
}
VARIANTS = tuple(VARIANT_TABLE)

# Named size presets: ModelConfig(**SIZES["tiny"], variant=...). "toy" is the default config (the
# paper's ratios at 64x128 input); "tiny" keeps the toy's grids with width 32, one block (tests, smoke runs).
SIZES = {
    "toy":  dict(enc_dim=128, enc_depth=4, enc_heads=4, pred_dim=128, pred_depth=4, pred_heads=4),
    "tiny": dict(enc_dim=32, enc_depth=1, enc_heads=2, pred_dim=32, pred_depth=1, pred_heads=2),
}


@dataclass
class ModelConfig:
    variant: str = "ad-e2e-jepa"  # one of VARIANTS
    img_h: int = 64               # input frame height (pixels)
    img_w: int = 128              # input frame width (pixels)
    patch: int = 8                # ViT patch size: grid (img_h/patch, img_w/patch) = (8, 16)
    enc_dim: int = 128            # encoder width D (the paper: ViT-L, 1024)
    enc_depth: int = 4            # encoder blocks
    enc_heads: int = 4            # encoder attention heads
    n_registers: int = 0          # DINOv2 register tokens (4 in the "_reg" checkpoints)
    pred_dim: int = 128           # predictor width
    pred_depth: int = 4           # predictor blocks
    pred_heads: int = 4           # predictor heads; head dim must be >= 6 for 3D RoPE
    mlp_ratio: float = 4.0        # MLP hidden width / model width (encoder and predictor)
    frames: int = 4               # K+1: the longest window the predictor sees
    action_dim: int = 3           # a_t = [dx, dy, dtheta] (Eq. 3)
    adaln_init: str = "zero"      # AdaLN modulation init: "zero" (AdaLN-zero) or "small" (N(0, 0.02)); see initialize_weights
    dino_action_emb: int = 16     # dino-wm: action embedding width concatenated onto each patch
    pred_residual: bool = False   # AdaLN predictor outputs z_j + delta instead of z_{j+1} (not in the
                                  # paper; the final LayerNorm otherwise erases each token's norm)
    seed: int = 0                 # seed of the random (frozen) encoder's init

    def __post_init__(self):
        if self.variant not in VARIANT_TABLE:
            raise ValueError(f"unknown variant {self.variant!r}; valid variants: {', '.join(VARIANTS)}")
        if self.img_h % self.patch or self.img_w % self.patch:
            raise ValueError(f"img {self.img_h}x{self.img_w} is not divisible by patch {self.patch}; "
                             f"resize frames or pick a patch size that divides both")
        Hp, Wp = self.grid
        if VARIANT_TABLE[self.variant]["projector"] == "conv" and (Hp % 4 or Wp % 4 or self.enc_dim % 4):
            raise ValueError(f"the projector's two stride-2 convs need a patch grid divisible by 4 and enc_dim "
                             f"divisible by 4, got grid {Hp}x{Wp}, enc_dim {self.enc_dim}; change img_h/img_w/patch")
        if self.enc_dim % self.enc_heads or self.pred_dim % self.pred_heads:
            raise ValueError("enc_dim must be divisible by enc_heads and pred_dim by pred_heads")
        if self.pred_dim // self.pred_heads < 6:
            raise ValueError("3D RoPE needs a predictor head dim >= 6 (three slices of >= 2); lower pred_heads")
        if self.adaln_init not in ("zero", "small"):
            raise ValueError(f"adaln_init must be 'zero' or 'small', got {self.adaln_init!r}")

    @property
    def grid(self):  # encoder patch grid (Hp, Wp)
        return self.img_h // self.patch, self.img_w // self.patch

    @property
    def proj_dim(self):  # D_proj = D_enc / 4 (the paper: 1024 -> 256)
        return self.enc_dim // 4

    @property
    def latent_grid(self):  # (h, w) of the z the predictor sees
        Hp, Wp = self.grid
        kind = VARIANT_TABLE[self.variant]["projector"]
        return {"conv": (Hp // 4, Wp // 4), "mlp-bn": (1, 1), None: (Hp, Wp)}[kind]

    @property
    def latent_dim(self):  # d
        return self.proj_dim if VARIANT_TABLE[self.variant]["projector"] == "conv" else self.enc_dim


# -----------------------------------------------------------------------------
# Small helpers

def modulate(x, shift, scale):
    # DiT's AdaLN: scale and shift a normalized activation by a conditioning-dependent amount
    return x * (1 + scale) + shift


def frame_causal_mask(T, n, device=None):
    """(T*n, T*n) bool, True = may attend: every token of frame j sees all tokens of frames <= j."""
    frame = torch.arange(T * n, device=device) // n  # frame index of each token (frame-major order)
    return frame[:, None] >= frame[None, :]


def rope_angles(positions, head_dim, base=10000.0):
    """3D RoPE tables for integer positions (L, 3) = (frame, row, col).

    The head dim is split into three equal even slices of width s, one per axis; the
    head_dim - 3s leftover dims are not rotated. Within a slice, pair i (i < s/2) turns by
    pos * omega_i with omega_i = base^(-i / (s/2)). Returns cos, sin, each (L, 3, s/2).
    """
    s = 2 * (head_dim // 6)  # e.g. head_dim 32 -> three slices of 10, 2 dims unrotated
    omega = base ** (-torch.arange(s // 2, dtype=torch.float64) / (s // 2))  # (s/2,)
    angles = positions.to(torch.float64)[:, :, None] * omega  # (L, 3, s/2)
    return angles.cos().float(), angles.sin().float()


def apply_rope(x, cos, sin):
    """Rotate x (..., L, head_dim) by the angles of rope_angles, rotate-half convention.

    In each axis slice, dims (i, i + s/2) form a pair and turn as one complex number:
    (x1, x2) -> (x1 cos - x2 sin, x1 sin + x2 cos). That is an exact rotation, so norms are
    kept and <R_p q, R_p' k> depends on p' - p only. (The public JEPA-WM code pairs the sin/cos
    halves inconsistently, which is neither; see REFERENCE.md.)
    """
    return rotate(x, *rope_tables(cos, sin, x.shape[-1]))


def rotate(x, C, S, perm, x_sw=None):
    """rope(x) = x * C + x[..., perm] * S with the precomputed tables of rope_tables.
    x_sw: x[..., perm] when the caller already has it (Attention's inference fold), else gathered."""
    x_sw = x[..., perm] if x_sw is None else x_sw
    return x * C.to(x.dtype) + x_sw * S.to(x.dtype)


class SwapPairs(torch.autograd.Function):
    """x[..., perm] for rope_tables' pair swap perm, on x's first len(perm) columns (training's RoPE).
    Autograd's backward of a gather is a scatter-add into zeros (index_put with accumulate, which
    runs serially on CPU: ~7 % of a rollout training step). The swap is its own inverse (perm[perm]
    is the identity), so the backward is the same gather, g[..., perm], into the first len(perm)
    columns of a zero gradient: the same values (each entry receives exactly one term)."""

    @staticmethod
    def forward(ctx, x, perm):
        ctx.save_for_backward(perm)
        ctx.width = x.shape[-1]
        return x[..., perm]

    @staticmethod
    def backward(ctx, g):                                   # g (..., len(perm))
        perm, = ctx.saved_tensors
        gx = g.new_zeros(*g.shape[:-1], ctx.width)
        gx[..., :len(perm)] = g[..., perm]
        return gx, None


def rope_tables(cos, sin, head_dim):
    """Full-width tables so that rope(x) = x * C + x[..., perm] * S (one gather, no stacks):
    C (L, head_dim) holds cos on both dims of a pair (1 on unrotated dims), S holds -sin on the
    first and +sin on the second dim of a pair (0 on unrotated dims), perm swaps the pair."""
    L, _, half = cos.shape
    n_rot = 6 * half
    C = torch.ones(L, head_dim, dtype=cos.dtype, device=cos.device)
    S = torch.zeros(L, head_dim, dtype=cos.dtype, device=cos.device)
    C[:, :n_rot] = torch.stack([cos, cos], dim=-2).flatten(-3)            # (L, 3, 2, s/2) -> (L, 6*half)
    S[:, :n_rot] = torch.stack([-sin, sin], dim=-2).flatten(-3)
    perm = torch.arange(head_dim, device=cos.device)
    p = perm[:n_rot].view(3, 2, half).flip(1).reshape(-1)                 # swap the two halves of each slice
    perm = torch.cat([p, perm[n_rot:]])
    return C, S, perm


def tile_rope(C, S, perm, n):
    """rope_tables' tables for n heads side by side, (L, n*head_dim) x2 and (n*head_dim,): rotate()
    then turns every head of a token-major row (..., L, n*head_dim) at once."""
    hd = C.shape[-1]
    return C.repeat(1, n), S.repeat(1, n), (torch.arange(n, device=perm.device)[:, None] * hd + perm).flatten()


# -----------------------------------------------------------------------------
# Building blocks. Parameter names follow DINOv2 so that its checkpoints load into the encoder.

class Attention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, mask=None, rope=None, prefix=None, keep=None, n_q=None):
        """x (B, L, D) -> (B, L, D). mask: rows for x's tokens, columns for every key (prefix + x).
        rope: tile_rope's tables (C, S, perm) for the 2*heads heads of q | k, one row per token of x.
        The three other optional arguments serve the planner (AdaLNPredictor.forward with n_shared/last_only):
          prefix (k, v), each (G, heads, Lp, hd): keys and values of Lp EARLIER tokens that every row of
                 a group of B/G consecutive rows shares (a KV cache; G = 1: all rows), put before x's
                 own; keep: a list that receives x's (k, v);
          n_q:   only x's last n_q tokens produce outputs (B, n_q, D); all of x still gives keys."""
        B, L, D = x.shape  # batch, tokens, width
        H, hd = self.heads, D // self.heads
        if rope is None:
            q, k, v = self.qkv(x).view(B, L, 3, H, hd).permute(2, 0, 3, 1, 4)  # each (B, heads, L, hd)
        else:
            # RoPE on q and k together while they are still token-major, (B, L, 2D) rows of q | k: the
            # same products as per head on (B, heads, L, hd) views (bit-equal), but over contiguous rows
            # of 2D instead of strided rows of hd, which CPU elementwise kernels run ~1.8x faster.
            C, S, perm = rope  # (L, 2D), (L, 2D), (2D,): tile_rope's tables for q's and k's 2H heads side by side
            if torch.is_grad_enabled():
                qkv = self.qkv(x)  # (B, L, 3D)
                qk_sw = SwapPairs.apply(qkv, perm)  # (B, L, 2D): q | k with each rotation pair swapped
            else:
                # Inference (the planner). RoPE's gather was the costliest single op of a rollout on
                # CPU (~20 % of it; bench.py --profile). But qk[..., perm] = (P W_qk) x + P b_qk is
                # itself linear in x: fold the pair swap P into the weights, and one matmul gives q, k,
                # v and their swapped copies. The swapped copies are the same dot products as q's own
                # entries, so the output is the gather path's (bit-equal here in fp32 and bf16; tested
                # to float64 rounding). The 2D extra output rows cost 4 D^2 more FLOPs per token, not
                # counted in predictor_flops, which counts the model's math. Training keeps the gather:
                # the fold would sum W_q's gradient in another order and change trained weights' bits.
                w, b = self.qkv.weight, self.qkv.bias  # (3D, D), (3D,)
                qkv = F.linear(x, torch.cat([w, w[perm]]), torch.cat([b, b[perm]]))  # (B, L, 5D): q, k, v, swapped q, k
                qk_sw = qkv[..., 3 * D:]  # (B, L, 2D)
            qk = rotate(qkv[..., :2 * D], C, S, perm, x_sw=qk_sw)  # (B, L, 2D)
            q, k = qk.view(B, L, 2, H, hd).permute(2, 0, 3, 1, 4)  # each (B, heads, L, hd)
            v = qkv[..., 2 * D:3 * D].view(B, L, H, hd).transpose(1, 2)  # (B, heads, L, hd)
        if keep is not None:
            keep.append((k, v))
        if prefix is not None:  # group g's cached keys and values serve its B/G rows (views, no copy)
            G = prefix[0].shape[0]
            pk, pv = (p[:, None].expand(G, B // G, *p.shape[1:]).flatten(0, 1) for p in prefix)  # (B, heads, Lp, hd)
            k = torch.cat([pk, k], dim=2)  # (B, heads, Lp+L, hd)
            v = torch.cat([pv, v], dim=2)
        if n_q is not None:
            q, mask, L = q[:, :, L - n_q:], mask[L - n_q:], n_q  # (B, heads, n_q, hd): the last n_q queries
        x = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, heads, L, hd)
        return self.proj(x.transpose(1, 2).reshape(B, L, D))  # (B, L, D)


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class ViTBlock(nn.Module):
    """Standard pre-norm transformer block (DINOv2 layout), used by the encoder and dino-wm."""

    def __init__(self, dim, heads, mlp_ratio):
        super().__init__()
        self.norm1, self.attn, self.ls1 = nn.LayerNorm(dim, eps=1e-6), Attention(dim, heads), LayerScale(dim)
        self.norm2, self.mlp, self.ls2 = nn.LayerNorm(dim, eps=1e-6), Mlp(dim, int(dim * mlp_ratio)), LayerScale(dim)

    def forward(self, x, mask=None, prefix=None, keep=None, n_q=None):
        """prefix/keep/n_q: the planner's KV cache and last-tokens-only outputs (Attention.forward)."""
        att = self.attn(self.norm1(x), mask, None, prefix, keep, n_q)  # (B, L or n_q, D)
        if n_q is not None:
            x = x[:, x.shape[1] - n_q:]
        x = x + self.ls1(att)
        return x + self.ls2(self.mlp(self.norm2(x)))


class ViT(nn.Module):
    """The image encoder Enc (Eq. 4): a plain ViT in DINOv2's parameter layout.

    forward: x (N, 3, H, W) ImageNet-normalized -> (cls (N, D), patches (N, Hp, Wp, D)).
    """

    def __init__(self, cfg):
        super().__init__()
        D, R = cfg.enc_dim, cfg.n_registers
        self.grid, self.n_registers = cfg.grid, R
        self.patch_embed = nn.ModuleDict({"proj": nn.Conv2d(3, D, cfg.patch, cfg.patch)})
        self.cls_token = nn.Parameter(torch.zeros(1, 1, D))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.grid[0] * self.grid[1], D))
        self.mask_token = nn.Parameter(torch.zeros(1, D))  # unused here (iBOT masking); kept so checkpoints load strictly
        if R:
            self.register_tokens = nn.Parameter(torch.zeros(1, R, D))
        self.blocks = nn.ModuleList(ViTBlock(D, cfg.enc_heads, cfg.mlp_ratio) for _ in range(cfg.enc_depth))
        self.norm = nn.LayerNorm(D, eps=1e-6)

    def forward(self, x):
        N, (Hp, Wp), R = x.shape[0], self.grid, self.n_registers
        x = self.patch_embed["proj"](x).flatten(2).transpose(1, 2)  # (N, Hp*Wp, D)
        x = torch.cat([self.cls_token.expand(N, -1, -1), x], dim=1) + self.pos_embed  # (N, 1+Hp*Wp, D)
        if R:  # registers go in after CLS, *after* the position embedding (they have none)
            x = torch.cat([x[:, :1], self.register_tokens.expand(N, -1, -1), x[:, 1:]], dim=1)  # (N, 1+R+Hp*Wp, D)
        for block in self.blocks:
            x = block(x)
        x = self.norm(x)
        return x[:, 0], x[:, 1 + R:].reshape(N, Hp, Wp, -1)  # (N, D), (N, Hp, Wp, D)


class AdaLNBlock(nn.Module):
    """Transformer block whose LayerNorms are modulated by each frame's action (DiT's AdaLN)."""

    def __init__(self, dim, heads, mlp_ratio):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)  # the affine part comes from the action
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, x, c, mask, rope, prefix=None, keep=None, last_only=False):
        """x (B, T*n, P) tokens, frame-major; c (B, T, P) one action embedding per frame.
        prefix/keep: the KV cache of Attention.forward; last_only: return only the last frame's
        n tokens (B, n, P) -- the planner's last block, whose other outputs nobody reads."""
        B, L, P = x.shape
        T = c.shape[1]
        n = L // T  # tokens per frame = h*w (NOT grid**2: the toy's grid is 2x4)
        # Frame j's modulation row is broadcast over its n tokens: view x as (B, T, n, P) and the
        # modulation as (B, T, 1, 6P), so no copy is made.
        mod = self.adaLN_modulation(c)[:, :, None]  # (B, T, 1, 6P)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = mod.chunk(6, dim=-1)  # each (B, T, 1, P)
        h = modulate(self.norm1(x).view(B, T, n, P), shift_msa, scale_msa).view(B, L, P)
        att = self.attn(h, mask, rope, prefix, keep, n_q=n if last_only else None)  # (B, L or n, P)
        if last_only:  # from here on only the last frame's tokens and modulation rows
            x, T, L = x[:, L - n:], 1, n
            gate_msa, shift_mlp, scale_mlp, gate_mlp = (m[:, -1:] for m in (gate_msa, shift_mlp, scale_mlp, gate_mlp))
        x = x + (gate_msa * att.view(B, T, n, P)).view(B, L, P)
        h = modulate(self.norm2(x).view(B, T, n, P), shift_mlp, scale_mlp).view(B, L, P)
        return x + (gate_mlp * self.mlp(h).view(B, T, n, P)).view(B, L, P)


def shared_prefix_cache(blocks, x, mask, rope=None, c=None):
    """The planner's KV cache of the frames every candidate shares.

    At rollout step j the window's first K+1-j frames are context frames under logged actions: the
    same for all N candidates. Attention is frame-causal, so their states never depend on the later
    (candidate-specific) frames: one batch-1 pass over them gives, at every block, the keys and values
    that all N rows would have computed. The N rows then run only their own frames, attending to
    [cached keys, own keys] (Attention's prefix). Exact up to float rounding; it only saves work.
    The same holds for G groups of candidates with one context each (train.py's ranking term: the
    wrong futures of each of G samples): a batch-G pass, one row per group.
    x (G, Ls, P) the shared tokens, mask the window's (L, L) mask; c (G, n_shared, P) AdaLN's
    conditioning (None: ViT blocks). Returns one (k, v) per block, each (G, heads, Ls, hd)."""
    Ls = x.shape[1]
    mask, kept = mask[:Ls, :Ls], []
    for block in blocks:
        if c is None:
            x = block(x, mask, keep=kept)
        else:
            x = block(x, c, mask, (rope[0][:Ls], rope[1][:Ls], rope[2]), keep=kept)
    return kept


class AdaLNPredictor(nn.Module):
    """Pred' of Eq. 8 (JEPA-WM's best predictor): AdaLN action conditioning + 3D RoPE, frame-causal.

    forward: z (B, T, h, w, d), a (B, T, 3) normalized -> (B, T, h, w, d), output j predicting frame j+1.
    """

    def __init__(self, cfg, d, h, w):
        super().__init__()
        P = cfg.pred_dim
        self.in_proj = nn.Linear(d, P)
        self.action_embed = nn.Linear(cfg.action_dim, P)  # E_a
        self.blocks = nn.ModuleList(AdaLNBlock(P, cfg.pred_heads, cfg.mlp_ratio) for _ in range(cfg.pred_depth))
        self.norm = nn.LayerNorm(P, eps=1e-6)
        self.out_proj = nn.Linear(P, d)
        self.residual = cfg.pred_residual
        # Tables for the longest window; a T-frame window uses the first T*h*w rows (frame-major order).
        t, r, col = torch.meshgrid(torch.arange(cfg.frames), torch.arange(h), torch.arange(w), indexing="ij")
        cos, sin = rope_angles(torch.stack([t, r, col], dim=-1).view(-1, 3), P // cfg.pred_heads)  # (frames*h*w, 3, s/2)
        # The per-head tables tiled for Attention's q | k rows: (frames*h*w, 2P) x2, (2P,)
        C, S, perm = tile_rope(*rope_tables(cos, sin, P // cfg.pred_heads), 2 * cfg.pred_heads)
        self.register_buffer("rope_C", C, persistent=False)
        self.register_buffer("rope_S", S, persistent=False)
        self.register_buffer("rope_perm", perm, persistent=False)
        self.register_buffer("mask", frame_causal_mask(cfg.frames, h * w), persistent=False)

    def forward(self, z, a, n_shared=0, last_only=False, groups=1):
        """n_shared, last_only, groups: the planner's exact savings (see shared_prefix_cache): the first
        n_shared frames are the same in every row of each of `groups` groups of consecutive rows; the
        output then covers frames n_shared.. only, or only the last frame: (B, T - n_shared or 1, h, w, d)."""
        B, T, h, w, d = z.shape  # batch, frames, latent grid, latent dim
        s, L, Ls = n_shared, T * h * w, n_shared * h * w  # shared frames; tokens in the window, in them
        rope, mask = (self.rope_C[:L], self.rope_S[:L], self.rope_perm), self.mask[:L, :L]
        prefix = [None] * len(self.blocks)
        if s:  # the shared frames once per group, from its first row: (G, Ls, P) tokens, (G, s, P) conditioning
            first = slice(None, None, B // groups)  # rows 0, B/G, 2B/G, ...
            prefix = shared_prefix_cache(self.blocks, self.in_proj(z[first, :s].reshape(groups, Ls, d)), mask, rope,
                                         self.action_embed(a[first, :s]))
            rope, mask = (rope[0][Ls:], rope[1][Ls:], rope[2]), mask[Ls:]  # the rows of the other frames
        x = self.in_proj(z[:, s:].reshape(B, L - Ls, d))  # (B, L - Ls, P)
        c = self.action_embed(a[:, s:])  # (B, T - s, P): E_a(a_j), one conditioning vector per frame
        for i, block in enumerate(self.blocks):
            x = block(x, c, mask, rope, prefix[i], last_only=last_only and i == len(self.blocks) - 1)
        T_out = 1 if last_only else T - s
        out = self.out_proj(self.norm(x)).view(B, T_out, h, w, d)  # (B, T_out, h, w, d)
        # Optional residual form: the final LayerNorm removes each token's norm, so the plain
        # predictor cannot even copy its input; z_j + delta makes "nothing moves" trivial.
        return z[:, T - T_out:] + out if self.residual else out


class ViTPredictor(nn.Module):
    """DINO-WM's predictor: learned (frame x patch) position embedding, the action embedded to a few
    dims and concatenated onto every patch token, standard frame-causal ViT blocks."""

    def __init__(self, cfg, d, h, w):
        super().__init__()
        E, P = cfg.dino_action_emb, cfg.pred_dim
        self.action_embed = nn.Linear(cfg.action_dim, E)
        self.in_proj = nn.Linear(d + E, P)
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.frames * h * w, P))
        self.blocks = nn.ModuleList(ViTBlock(P, cfg.pred_heads, cfg.mlp_ratio) for _ in range(cfg.pred_depth))
        self.norm = nn.LayerNorm(P, eps=1e-6)
        self.out_proj = nn.Linear(P, d)
        self.register_buffer("mask", frame_causal_mask(cfg.frames, h * w), persistent=False)

    def forward(self, z, a, n_shared=0, last_only=False, groups=1):
        """n_shared, last_only, groups: as AdaLNPredictor.forward (the planner's exact savings)."""
        B, T, h, w, d = z.shape
        s, n, L = n_shared, h * w, T * h * w
        mask = self.mask[:L, :L]
        prefix = [None] * len(self.blocks)
        if s:  # the shared frames once per group, from its first row
            first = slice(None, None, B // groups)
            prefix = shared_prefix_cache(self.blocks, self.tokens(z[first, :s], a[first, :s], 0), mask)
            mask = mask[s * n:]  # the rows of the other frames
        x = self.tokens(z[:, s:], a[:, s:], s)  # (B, L - s*n, P)
        for i, block in enumerate(self.blocks):
            x = block(x, mask, prefix[i], n_q=n if last_only and i == len(self.blocks) - 1 else None)
        T_out = 1 if last_only else T - s
        return self.out_proj(self.norm(x)).view(B, T_out, h, w, d)  # (B, T_out, h, w, d)

    def tokens(self, z, a, f0):
        """z (B, T, h, w, d), a (B, T, 3) of the window's frames f0.. -> (B, T*h*w, P) input tokens."""
        B, T, h, w, d = z.shape
        e = self.action_embed(a)[:, :, None, None, :].expand(B, T, h, w, -1)  # (B, T, h, w, E): tiled over patches
        pos = self.pos_embed[:, f0 * h * w:(f0 + T) * h * w]  # (1, T*h*w, P): those frames' positions
        return self.in_proj(torch.cat([z, e], dim=-1).reshape(B, T * h * w, -1)) + pos  # (B, T*h*w, P)


# -----------------------------------------------------------------------------

class WorldModel(nn.Module):
    """Enc -> Proj -> Pred' for any of VARIANTS, built from a ModelConfig alone.

    embed(frames) = project(encode(frames)) gives latents z (B, T, h, w, d); predict(z, a) the
    one-step-shifted sequence; rollout(...) the autoregressive future under candidate actions.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg, spec = cfg, VARIANT_TABLE[cfg.variant]
        self.encoder_frozen = not spec["train_encoder"]
        D, d, (h, w) = cfg.enc_dim, cfg.latent_dim, cfg.latent_grid
        self.encoder = ViT(cfg)
        if spec["projector"] == "conv":
            # Eq. 7: z = Proj(s), two stride-2 convs: (Hp, Wp) -> (Hp/4, Wp/4), D -> D/4. The hidden
            # width D/2 is our choice (the paper gives only the two end widths).
            self.projector = nn.Sequential(nn.Conv2d(D, D // 2, 2, stride=2), nn.GELU(),
                                           nn.Conv2d(D // 2, d, 2, stride=2))
        elif spec["projector"] == "mlp-bn":
            # LeWM: BatchNorm, because the ViT's final LayerNorm otherwise fights SIGReg (REFERENCE.md)
            self.projector = nn.Sequential(nn.Linear(D, 4 * D), nn.BatchNorm1d(4 * D), nn.GELU(), nn.Linear(4 * D, d))
        else:
            self.projector = nn.Identity()  # jepa-wm, dino-wm predict the frozen encoder's patches directly
        self.predictor = (AdaLNPredictor if spec["predictor"] == "adaln" else ViTPredictor)(cfg, d, h, w)
        # Action normalization; train.py sets these from training-set statistics. Persistent, so they
        # travel with the checkpoint and plan.py normalizes exactly like training did.
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self.register_buffer("img_mean", torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1), persistent=False)
        self.initialize_weights()
        if self.encoder_frozen:
            self.encoder.requires_grad_(False)
            self.encoder.eval()

    def initialize_weights(self):
        # 1) The encoder draws from a local generator seeded with cfg.seed, so the random frozen encoder
        #    is the same on every construction whatever the global RNG (train.py and plan.py must agree).
        #    Xavier-uniform keeps activations O(1) through the blocks, and LayerScale stays at 1.0
        #    (DINOv2 trains from 1e-5): with a tiny LayerScale a random ViT is just a patch embedding.
        g, enc = torch.Generator().manual_seed(self.cfg.seed), self.encoder
        for m in enc.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight, generator=g)
                nn.init.zeros_(m.bias)
        conv = enc.patch_embed["proj"]
        nn.init.xavier_uniform_(conv.weight.view(conv.weight.shape[0], -1), generator=g)  # as a (D, 3*p*p) matrix
        nn.init.zeros_(conv.bias)
        nn.init.trunc_normal_(enc.pos_embed, std=0.02, generator=g)
        nn.init.normal_(enc.cls_token, std=1e-6, generator=g)
        if enc.n_registers:
            nn.init.normal_(enc.register_tokens, std=1e-6, generator=g)
        # 2) Predictor (and the lewm MLP projector): Xavier linears from the global RNG, as DiT.
        for m in [*self.predictor.modules(), *self.projector.modules()]:
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        if isinstance(self.predictor, ViTPredictor):
            nn.init.trunc_normal_(self.predictor.pos_embed, std=0.02)
        else:
            # AdaLN modulation. "zero" (AdaLN-zero, DiT/LeWM): every gate starts at 0, so each block starts
            # as the identity. It still learns: dL/dgate = (branch output) * dL/dx is nonzero, so the
            # modulation weights move on step 1 and the branches get gradient from then on. The cost is
            # that the action, which enters only through the modulation, has no effect at init.
            # "small": N(0, 0.02), every block and the action active from step 0.
            for block in self.predictor.blocks:
                lin = block.adaLN_modulation[-1]
                if self.cfg.adaln_init == "zero":
                    nn.init.zeros_(lin.weight)
                else:
                    nn.init.normal_(lin.weight, std=0.02)
                nn.init.zeros_(lin.bias)
        # 3) The conv projector keeps PyTorch's default (Kaiming-uniform) init. Never zero its last layer:
        #    z = 0 is total collapse, where SIGReg's gradient is exactly 0 and nothing could pull it out.

    def train(self, mode=True):
        super().train(mode)
        if self.encoder_frozen:
            self.encoder.eval()  # a frozen encoder always stays in eval mode
        return self

    def normalize_actions(self, a):
        return (a - self.action_mean) / self.action_std

    # --- Eq. 4: s = Enc(I) -----------------------------------------------------
    def encode(self, frames):
        """frames (B, T, 3, H, W) uint8, or float in [0, 1] -> s (B, T, Hp, Wp, D) patch grid;
        for lewm the CLS token (B, T, D) instead, since that is what its projector consumes.
        A (B, 3, H, W) input gives the same outputs without the T axis. The frozen variants run
        under no_grad; lewm's encoder is trained end to end, so it keeps the graph."""
        cfg = self.cfg
        single = frames.dim() == 4
        if single:
            frames = frames[:, None]
        if frames.dim() != 5 or tuple(frames.shape[2:]) != (3, cfg.img_h, cfg.img_w):
            raise ValueError(f"expected frames of shape (B, T, 3, {cfg.img_h}, {cfg.img_w}) or (B, 3, {cfg.img_h}, "
                             f"{cfg.img_w}), got {tuple(frames.shape)}; resize the frames (RGB, channels first) "
                             f"or set ModelConfig(img_h=..., img_w=...) to their size")
        B, T = frames.shape[:2]
        x = frames.flatten(0, 1).to(self.img_mean.dtype)  # (B*T, 3, H, W)
        if frames.dtype == torch.uint8:
            x = x / 255
        elif x.numel() and x.max() > 1.5:
            raise ValueError("float frames must lie in [0, 1]; pass uint8 frames or divide by 255")
        x = (x - self.img_mean) / self.img_std  # ImageNet statistics, as DINOv2/v3 were trained with
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.encoder_frozen):
            cls, patches = self.encoder(x)  # (B*T, D), (B*T, Hp, Wp, D)
        s = cls.view(B, T, -1) if cfg.variant == "lewm" else patches.view(B, T, *patches.shape[1:])  # (B, T, D) | (B, T, Hp, Wp, D)
        return s[:, 0] if single else s

    # --- Eq. 7: z = Proj(s) ----------------------------------------------------
    def project(self, s):
        """s from encode -> z (B, T, h, w, d); inputs without the T axis give outputs without it."""
        kind = VARIANT_TABLE[self.cfg.variant]["projector"]
        single = s.dim() == (2 if kind == "mlp-bn" else 4)
        if single:
            s = s[:, None]
        B, T = s.shape[:2]
        if kind == "conv":  # applied to each frame independently: fold T into the batch
            x = s.flatten(0, 1).permute(0, 3, 1, 2)  # (B*T, D, Hp, Wp) channels-first for Conv2d
            x = self.projector(x)  # (B*T, d, Hp/4, Wp/4)
            z = x.permute(0, 2, 3, 1).unflatten(0, (B, T)).contiguous()  # (B, T, h, w, d)
        elif kind == "mlp-bn":
            z = self.projector(s.flatten(0, 1)).view(B, T, 1, 1, -1)  # (B*T, D) -> (B, T, 1, 1, d)
        else:
            z = s
        return z[:, 0] if single else z

    def embed(self, frames):
        return self.project(self.encode(frames))

    # --- Eq. 8: zhat_{t-K+1:t+1} = Pred'(z_{t-K:t}, E_a(a_{t-K:t})) ------------
    def predict(self, z, a, n_shared=0, last_only=False, groups=1):
        """z (B, T, h, w, d) with T <= cfg.frames, a (B, T, 3) raw actions ->
        zhat (B, T, h, w, d): the one-step-shifted sequence, output j predicts frame j+1.
        n_shared, last_only, groups: the planner's savings (plan_rollout): only the outputs of frames
        n_shared.. (or of the last frame) are returned, the first n_shared frames being the same
        in every row of each of `groups` groups of B/groups consecutive rows and computed once per group."""
        cfg, (h, w), d = self.cfg, self.cfg.latent_grid, self.cfg.latent_dim
        if z.dim() != 5 or tuple(z.shape[2:]) != (h, w, d):
            raise ValueError(f"expected z of shape (B, T, {h}, {w}, {d}) for {cfg.variant}, got {tuple(z.shape)}; "
                             f"pass project(encode(frames))")
        B, T = z.shape[:2]
        if not 1 <= T <= cfg.frames:
            raise ValueError(f"the predictor takes 1..{cfg.frames} frames, got {T}; raise ModelConfig(frames=...)")
        if tuple(a.shape) != (B, T, cfg.action_dim):
            raise ValueError(f"expected actions of shape ({B}, {T}, {cfg.action_dim}), got {tuple(a.shape)}")
        if not 0 <= n_shared < T:
            raise ValueError(f"n_shared={n_shared} must leave at least one of the {T} frames per row")
        if groups < 1 or B % groups:
            raise ValueError(f"groups={groups} must divide the batch of {B} rows into equal groups")
        return self.predictor(z, self.normalize_actions(a.to(z.dtype)), n_shared, last_only, groups)

    # --- Appendix, Eqs. 19-22: autoregressive rollout ---------------------------
    def rollout(self, z_context, a_context, future_actions, tbptt=False, first_pred=None, shared_context=False):
        """z_context (G, K+1, h, w, d) = z_{t-K..t}; a_context (G, K, 3) = a_{t-K..t-1};
        future_actions (B, F, 3) = a_t..a_{t+F-1}. Returns zhat_{t+1..t+F} (B, F, h, w, d).

        G divides B: context g serves the B/G consecutive candidates g*B/G .. (g+1)*B/G - 1. G = B is
        one context per row (training); G = 1 is the planner's one scene, broadcast (expand, no copy)
        over its B candidate trajectories; 1 < G < B is train.py's ranking term (each sample's wrong futures).
        tbptt: detach the window before every predictor call but the first (Eq. 21), so step j's
        output has gradient through its own call only. first_pred (B, h, w, d): use it as
        zhat_{t+1} instead of calling the predictor (train.py reuses the teacher-forced window, Eq. 20).
        shared_context: compute every group's context frames once (see plan_rollout; same values).
        """
        B, n_future = future_actions.shape[:2]
        G, K1 = z_context.shape[:2]  # contexts, K+1 frames per window
        if a_context.shape[1] != K1 - 1 or B % G or a_context.shape[0] != G:
            raise ValueError(f"expected z_context (G, K+1, h, w, d) and a_context (G, K, 3) with G dividing the {B} "
                             f"candidates, got {tuple(z_context.shape)} and {tuple(a_context.shape)}")
        per_row = (lambda x: x.expand(B, *x.shape[1:])) if G in (1, B) else (lambda x: x.repeat_interleave(B // G, 0))
        z_win = per_row(z_context)  # (B, K+1, h, w, d), Eq. 19
        actions = torch.cat([per_row(a_context), future_actions], dim=1)  # (B, K+F, 3): a_{t-K}..a_{t+F-1}
        preds = []
        for j in range(1, n_future + 1):
            if j == 1 and first_pred is not None:
                z_next = first_pred
            else:
                a_win = actions[:, j - 1:j - 1 + K1]  # (B, K+1, 3): a_{t-K+j-1}..a_{t+j-1}, the last one leaves the last frame
                z_in = z_win.detach() if (tbptt and j > 1) else z_win  # Eq. 21: sg(window) after the first call
                if shared_context:  # frames 0 .. K-j are context frames under logged actions, one set per group
                    z_next = self.predict(z_in, a_win, max(0, K1 - j), last_only=True, groups=G)[:, -1]  # (B, h, w, d)
                else:
                    z_next = self.predict(z_in, a_win)[:, -1]  # (B, h, w, d) = zhat_{t+j}
            preds.append(z_next)
            z_win = torch.cat([z_win[:, 1:], z_next[:, None]], dim=1)  # Eq. 22: drop the oldest, append zhat_{t+j}
        return torch.stack(preds, dim=1)  # (B, F, h, w, d)

    @torch.no_grad()
    def plan_rollout(self, z_context, a_context, future_actions):
        """rollout() for planning: the same zhat_{t+1..t+F} (B, F, h, w, d) up to float rounding, with
        two savings that follow from the frame-causal mask, for a batch-1 context shared by B candidates.
          1. Step j's window (K+1 frames) starts with K+1-j context frames whose actions are logged
             (a_win[i] = a_{t-K+j-1+i} is a candidate's action only from i = K+1-j on): those frames
             are the same for all candidates and run once, at batch 1 (shared_prefix_cache).
          2. rollout() keeps only the last frame's output of every call, so the last block, the final
             norm and out_proj run on that frame's tokens alone (last_only).
        With K = 3, F = 8 and 4 blocks a candidate runs 86 instead of 128 frame-blocks (the last block
        still computes q, k, v for all its frames): 1.41x fewer FLOPs for ad-e2e-jepa, 1.45x for jepa-wm
        (`python model.py` prints both counts; tests/test_model.py checks the equality in float64)."""
        if z_context.shape[0] != 1 or a_context.shape[0] != 1 or a_context.shape[1] != z_context.shape[1] - 1:
            raise ValueError(f"plan_rollout shares ONE context over the candidates: expected z_context (1, K+1, h, w, d) "
                             f"and a_context (1, K, 3), got {tuple(z_context.shape)} and {tuple(a_context.shape)}; "
                             f"use rollout() for per-row contexts")
        return self.rollout(z_context, a_context, future_actions, shared_context=True)

    # --- loading ----------------------------------------------------------------
    @staticmethod
    def _check_state_dict(own, sd, hint):
        missing, unexpected = sorted(own.keys() - sd.keys()), sorted(sd.keys() - own.keys())
        bad = [f"{k}: got {tuple(sd[k].shape)}, expected {tuple(own[k].shape)}"
               for k in sorted(own.keys() & sd.keys()) if sd[k].shape != own[k].shape]
        if missing or unexpected or bad:
            raise ValueError(f"{hint}\n  missing keys: {missing}\n  unexpected keys: {unexpected}\n"
                             f"  shape mismatches: {bad}")

    def load_dinov2(self, state_dict_or_path):
        """Load a DINOv2-layout state dict (or a path to one) into the encoder, strictly. The patch part of
        pos_embed is bicubic-resized from its square pretraining grid to (Hp, Wp); the CLS position is kept."""
        sd = state_dict_or_path
        if isinstance(sd, (str, Path)):
            sd = torch.load(sd, map_location="cpu", weights_only=True)
        sd, (Hp, Wp) = dict(sd), self.cfg.grid
        pe = sd.get("pos_embed")
        if pe is not None and pe.dim() == 3 and pe.shape[1] != 1 + Hp * Wp:
            G = math.isqrt(pe.shape[1] - 1)
            if G * G != pe.shape[1] - 1:
                raise ValueError(f"pos_embed has {pe.shape[1] - 1} patch positions, not a square grid")
            grid = pe[:, 1:].reshape(1, G, G, -1).permute(0, 3, 1, 2).float()  # (1, D, G, G)
            grid = F.interpolate(grid, size=(Hp, Wp), mode="bicubic", align_corners=False)  # (1, D, Hp, Wp)
            grid = grid.permute(0, 2, 3, 1).reshape(1, Hp * Wp, -1).to(pe.dtype)  # (1, Hp*Wp, D)
            sd["pos_embed"] = torch.cat([pe[:, :1], grid], dim=1)  # (1, 1+Hp*Wp, D), CLS position unchanged
        c = self.cfg
        self._check_state_dict(self.encoder.state_dict(), sd, (
            f"this checkpoint does not fit the encoder (enc_dim={c.enc_dim}, enc_depth={c.enc_depth}, "
            f"patch={c.patch}, n_registers={c.n_registers}); set ModelConfig to the checkpoint's architecture "
            f"(e.g. DINOv2 ViT-S/14: enc_dim=384, enc_depth=12, enc_heads=6, patch=14; '_reg': n_registers=4)"))
        self.encoder.load_state_dict(sd, strict=True)

    @classmethod
    def from_checkpoint(cls, ckpt):
        """Rebuild from ckpt["model_config"] (a dict of ModelConfig fields), load ckpt["model"] strictly."""
        if isinstance(ckpt, (str, Path)):
            ckpt = torch.load(ckpt, map_location="cpu", weights_only=True)
        unknown = set(ckpt["model_config"]) - {f.name for f in dataclasses.fields(ModelConfig)}
        if unknown:
            raise ValueError(f"checkpoint model_config has unknown fields {sorted(unknown)}; it was written by "
                             f"another version of model.py")
        model = cls(ModelConfig(**ckpt["model_config"]))
        cls._check_state_dict(model.state_dict(), ckpt["model"],
                              "the checkpoint's model_config does not match its weights (ckpt['model'])")
        model.load_state_dict(ckpt["model"], strict=True)
        return model

    # --- accounting ---------------------------------------------------------------
    def param_count(self):
        n = lambda params: sum(p.numel() for p in params)
        return dict(trainable=n(p for p in self.parameters() if p.requires_grad),
                    frozen=n(p for p in self.parameters() if not p.requires_grad),
                    encoder=n(self.encoder.parameters()), projector=n(self.projector.parameters()),
                    predictor=n(self.predictor.parameters()))

    def predictor_flops(self, batch=1, T=None, n_shared=0, last_only=False):
        """Analytic FLOPs of one predict(z, a, n_shared, last_only) call on (batch, T) frames: 2 x MACs of
        every linear layer plus the QK^T and AV matmuls. Attention is counted dense (SDPA computes the
        masked scores too); elementwise work (norms, softmax, RoPE, modulate) is left out. n_shared
        frames run once at batch 1; last_only: the last block's attention output, out-projection and
        MLP and the final out_proj run on the last frame's tokens only (AdaLNPredictor.forward)."""
        c = self.cfg
        T = T or c.frames
        (h, w), d, P = c.latent_grid, c.latent_dim, c.pred_dim
        n, hidden, E = h * w, int(P * c.mlp_ratio), c.dino_action_emb
        # torch.compile wraps the predictor in an OptimizedModule (plan.py / bench.py --compile): look inside
        adaln = isinstance(getattr(self.predictor, "_orig_mod", self.predictor), AdaLNPredictor)

        def block(Lq, Lk, Lo, frames):  # Lq tokens give q, k, v; Lk keys in all; Lo tokens go on
            f = 2 * Lq * P * 3 * P + 2 * 2 * Lo * Lk * P + 2 * Lo * P * (P + 2 * hidden)  # qkv, QK^T + AV, proj + MLP
            return f + (2 * frames * P * 6 * P if adaln else 0)  # AdaLN modulation: once per frame, not per token

        def tokens_in(frames):  # E_a and in_proj of `frames` frames
            return 2 * frames * c.action_dim * P + 2 * frames * n * d * P if adaln else \
                2 * frames * c.action_dim * E + 2 * frames * n * (d + E) * P

        s, r = n_shared, T - n_shared  # shared frames (batch 1), the row's own frames (batch `batch`)
        shared = tokens_in(s) + c.pred_depth * block(s * n, s * n, s * n, s) if s else 0
        last_out = n if last_only else r * n
        own = (tokens_in(r) + (c.pred_depth - 1) * block(r * n, T * n, r * n, r)
               + block(r * n, T * n, last_out, r) + 2 * last_out * P * d)  # ... + out_proj
        return shared + batch * own

    def plan_rollout_flops(self, batch, n_future):
        """Analytic FLOPs of plan_rollout for `batch` candidates and n_future steps (the K+1 = cfg.frames window)."""
        K1 = self.cfg.frames
        return sum(self.predictor_flops(batch, K1, max(0, K1 - j), True) for j in range(1, n_future + 1))


if __name__ == "__main__":
    K1, n_future, n_cand = 4, 8, 256
    print(f"default ModelConfig; one predictor call = batch 1, K+1={K1} frames; rollout = {n_future} steps x {n_cand} candidates")
    print(f"{'variant':12s} {'trainable':>10s} {'frozen':>8s} {'enc grid':>10s} {'latent':>9s} {'tokens':>6s} "
          f"{'GFLOP/call':>10s} {'GFLOP/rollout':>13s} {'GFLOP/plan_rollout':>18s}")
    for variant in VARIANTS:
        cfg = ModelConfig(variant=variant)
        model = WorldModel(cfg)
        pc, (Hp, Wp), (h, w) = model.param_count(), cfg.grid, cfg.latent_grid
        call, roll = model.predictor_flops(1, K1), n_future * model.predictor_flops(n_cand, K1)
        print(f"{variant:12s} {pc['trainable'] / 1e6:9.3f}M {pc['frozen'] / 1e6:7.3f}M {f'{Hp}x{Wp}x{cfg.enc_dim}':>10s} "
              f"{f'{h}x{w}x{cfg.latent_dim}':>9s} {K1 * h * w:6d} {call / 1e9:10.4f} {roll / 1e9:13.1f} "
              f"{model.plan_rollout_flops(n_cand, n_future) / 1e9:18.1f}")
