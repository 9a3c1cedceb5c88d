"""Tests of model.py: shapes and reductions, the frozen encoder, causality, AdaLN on a non-square grid,
RoPE against complex numbers, DINOv2 loading, checkpoints, rollout equivalences and TBPTT.
Each compares against an independent reference or a known property. Run: python -m pytest -q tests/test_model.py"""
import dataclasses
import os
import sys

import pytest
import torch
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from model import (SIZES, VARIANTS, Attention, ModelConfig, WorldModel, apply_rope, modulate,  # noqa: E402
                   SwapPairs, rope_angles, rope_tables, tile_rope)


def tiny(variant="ad-e2e-jepa", **kw):
    torch.manual_seed(0)
    return WorldModel(ModelConfig(variant=variant, **{**SIZES["tiny"], **kw}))


def frames(B=2, T=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (B, T, 3, 64, 128), dtype=torch.uint8, generator=g)


def latents(model, B=2, T=4, seed=0):
    (h, w), d = model.cfg.latent_grid, model.cfg.latent_dim
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, h, w, d, generator=g), torch.randn(B, T, 3, generator=g)


def test_token_and_dim_reductions():
    m = tiny()
    s = m.encode(frames())
    z = m.project(s)
    assert s.shape == (2, 3, 8, 16, 32) and z.shape == (2, 3, 2, 4, 8)
    assert (8 * 16) // (2 * 4) == 16 and s.shape[-1] // z.shape[-1] == 4  # 16x fewer tokens, 4x smaller dim
    assert m.encode(frames()[:, 0]).shape == (2, 8, 16, 32)  # a missing T axis passes through
    # each latent cell (r, c) of frame t sees exactly its own 4x4 block of patches of frame t
    s2 = s.clone()
    s2[:, 1, 0:4, 4:8] += 1.0
    changed = (m.project(s2) - z).abs().amax(dim=(0, 4)) > 0  # (T, h, w)
    expected = torch.zeros(3, 2, 4, dtype=torch.bool)
    expected[1, 0, 1] = True
    assert torch.equal(changed, expected)
    assert tiny("jepa-wm").embed(frames()).shape == (2, 3, 8, 16, 32)  # identity projector
    assert tiny("lewm").embed(frames()).shape == (2, 3, 1, 1, 32)  # one CLS-derived token per frame


def test_encoder_frozen_and_deterministic():
    m = tiny()
    m.train()
    assert not m.encoder.training and m.predictor.training
    assert not any(p.requires_grad for p in m.encoder.parameters())
    enc0 = {k: v.clone() for k, v in m.encoder.state_dict().items()}
    proj0 = m.projector[0].weight.clone()
    opt = torch.optim.AdamW(m.parameters(), lr=1e-2)
    z = m.embed(frames(T=4))
    a = torch.randn(2, 3, 3)
    (F.mse_loss(m.predict(z[:, :-1], a), z[:, 1:].detach()) + z.pow(2).mean()).backward()
    opt.step()
    assert all(p.grad is None for p in m.encoder.parameters())
    assert all(torch.equal(v, enc0[k]) for k, v in m.encoder.state_dict().items())
    assert not torch.equal(m.projector[0].weight, proj0)  # the step did update the trainable parts
    # the random encoder depends on cfg.seed only, not on the global RNG state
    torch.manual_seed(123)
    other = WorldModel(ModelConfig(**SIZES["tiny"]))
    assert all(torch.equal(v, enc0[k]) for k, v in other.encoder.state_dict().items())
    assert not torch.equal(WorldModel(ModelConfig(**SIZES["tiny"], seed=1)).encoder.pos_embed, enc0["pos_embed"])


@pytest.mark.parametrize("variant", ["ad-e2e-jepa", "dino-wm", "lewm"])
def test_frame_causality(variant):
    m = tiny(variant, adaln_init="small").eval()  # "small": blocks active at init, so attention matters
    z, a = latents(m)
    j = 2
    z2, a2 = z.clone(), a.clone()
    z2[:, j, 0, 0] += torch.randn_like(z2[:, j, 0, 0])  # one token of frame j
    a2[:, j] += 1.0
    out, out_z, out_a = m.predict(z, a), m.predict(z2, a), m.predict(z, a2)
    for other in (out_z, out_a):
        assert torch.allclose(out[:, :j], other[:, :j], atol=1e-6)  # the past does not see frame j
        assert (out[:, j:] - other[:, j:]).abs().amax(dim=(0, 2, 3, 4)).min() > 1e-5  # frames >= j all do
    if m.cfg.latent_grid != (1, 1):  # tokens of frame j see each other (the mask is <=, not <)
        assert (out[:, j, -1, -1] - out_z[:, j, -1, -1]).abs().max() > 1e-5


def test_adaln_broadcast_on_non_square_grid():
    m = tiny(adaln_init="small").eval()
    assert m.cfg.latent_grid == (2, 4)
    z, a = latents(m)
    a2 = a.clone()
    a2[:, 1] += 1.0  # change frame 1's action only
    out, out2 = m.predict(z, a), m.predict(z, a2)
    assert torch.allclose(out[:, 0], out2[:, 0], atol=1e-6)
    assert all((out[:, t] - out2[:, t]).abs().max() > 1e-5 for t in (1, 2, 3))
    # hand-computed block: token i belongs to frame i // 8 and gets that frame's modulation
    block, P = m.predictor.blocks[0], m.cfg.pred_dim
    B, T, n = 2, 4, 8
    x, c = torch.randn(B, T * n, P), torch.randn(B, T, P)
    mask, rope = m.predictor.mask, (m.predictor.rope_C, m.predictor.rope_S, m.predictor.rope_perm)
    mods = torch.stack([block.adaLN_modulation(c[:, i // n]) for i in range(T * n)], dim=1)  # (B, T*n, 6P)
    sh_a, sc_a, g_a, sh_m, sc_m, g_m = mods.split(P, dim=-1)
    ln = lambda v: F.layer_norm(v, (P,), eps=1e-6)
    ref = x + g_a * block.attn(ln(x) * (1 + sc_a) + sh_a, mask, rope)
    ref = ref + g_m * block.mlp(ln(ref) * (1 + sc_m) + sh_m)
    assert torch.allclose(block(x, c, mask, rope), ref, atol=1e-5)
    assert torch.equal(modulate(x, sh_a, sc_a), x * (1 + sc_a) + sh_a)


@pytest.mark.parametrize("variant", ["ad-e2e-jepa", "jepa-wm"])
def test_inference_rope_fold_equals_the_gather(variant):
    # Attention without autograd takes RoPE's swapped copies q[..., perm], k[..., perm] from extra
    # rows of the qkv matmul instead of gathering them (model.py). The same numbers, up to rounding:
    m = tiny(variant, pred_depth=2, adaln_init="small").eval().double()
    z, a = latents(m, B=3, T=4)
    z, a = z.double(), a.double()
    with torch.enable_grad():
        gather = m.predict(z, a)
    with torch.no_grad():
        fold = m.predict(z, a)
    torch.testing.assert_close(fold, gather.detach(), rtol=1e-12, atol=1e-12)
    assert not torch.equal(gather.detach(), m.predict(z, a.flip(1)).detach())  # the check can fail


def test_swap_pairs_backward_is_the_gather_backward():
    # Training's RoPE takes q | k's pair-swapped copy with SwapPairs, whose backward is a gather by
    # the same permutation (it is its own inverse) instead of autograd's scatter-add: the same bits.
    g = torch.Generator().manual_seed(0)
    _, _, perm = tile_rope(*rope_tables(*rope_angles(torch.zeros(5, 3), 16), 16), 4)   # 2 heads of q | k
    assert torch.equal(perm[perm], torch.arange(len(perm))) and not torch.equal(perm, torch.arange(len(perm)))
    x = torch.randn(3, 5, 96, generator=g, requires_grad=True)                # (B, L, 3D), D = 32
    up = torch.randn(3, 5, 64, generator=g)
    y = SwapPairs.apply(x, perm)
    assert torch.equal(y, x[..., perm])
    gx, = torch.autograd.grad((y * up).sum(), x)
    want, = torch.autograd.grad((x[..., perm] * up).sum(), x)
    assert torch.equal(gx, want) and torch.equal(gx[..., 64:], torch.zeros(3, 5, 32))


def test_attention_rotates_every_head_of_q_and_k():
    # Attention turns q and k while token-major, all heads at once (tile_rope's tables); the
    # per-head reference: split q, k, v into heads, apply_rope to each, softmax(q k^T / sqrt(hd)) v.
    g = torch.Generator().manual_seed(0)
    B, L, D, H = 2, 16, 64, 4                                          # head dim 16: 12 rotated, 4 not
    hd = D // H
    att = Attention(D, H).double()
    x = torch.randn(B, L, D, generator=g, dtype=torch.float64)
    pos = torch.randint(0, 6, (L, 3), generator=g)
    cos, sin = rope_angles(pos, hd)
    mask = torch.rand(L, L, generator=g) < 0.7
    mask |= torch.eye(L, dtype=torch.bool)                             # every row sees itself
    q, k, v = att.qkv(x).view(B, L, 3, H, hd).permute(2, 0, 3, 1, 4)   # each (B, H, L, hd)
    q, k = apply_rope(q, cos.double(), sin.double()), apply_rope(k, cos.double(), sin.double())
    s = (q @ k.transpose(-1, -2) / hd ** 0.5).masked_fill(~mask, float("-inf"))
    ref = att.proj((s.softmax(-1) @ v).transpose(1, 2).reshape(B, L, D))
    rope = tile_rope(*rope_tables(cos.double(), sin.double(), hd), 2 * H)     # q | k's 2H heads
    with torch.no_grad():                                              # the inference fold
        torch.testing.assert_close(att(x, mask, rope), ref.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(att(x, mask, rope), ref, rtol=1e-12, atol=1e-12)   # the gather
    assert not torch.allclose(att(x, mask, None), ref, atol=1e-3)      # the check can fail


def test_rope_is_a_relative_rotation():
    g = torch.Generator().manual_seed(0)
    hd, L = 32, 6
    pos = torch.randint(-20, 20, (L, 3), generator=g)
    shift = torch.randint(-20, 20, (1, 3), generator=g)
    q, k = torch.randn(L, hd, generator=g), torch.randn(L, hd, generator=g)
    rq, rk = apply_rope(q, *rope_angles(pos, hd)), apply_rope(k, *rope_angles(pos, hd))
    sq, sk = apply_rope(q, *rope_angles(pos + shift, hd)), apply_rope(k, *rope_angles(pos + shift, hd))
    assert torch.allclose(rq.norm(dim=-1), q.norm(dim=-1), atol=1e-5)
    assert torch.allclose(rq @ rk.T, sq @ sk.T, atol=1e-4)  # scores depend on relative positions only
    assert not torch.allclose(rq @ rk.T, q @ k.T, atol=1e-2)  # ... and it does rotate
    # independent reference: each slice's pairs (x_i, x_{i+5}) as complex numbers times e^{i pos omega_i}
    s, omega = 10, 10000.0 ** (-torch.arange(5, dtype=torch.float64) / 5)
    ref = q.double().clone()
    for axis in range(3):
        sl = q.double()[:, axis * s:(axis + 1) * s]
        zc = torch.complex(sl[:, :5], sl[:, 5:]) * torch.exp(1j * pos[:, axis:axis + 1].double() * omega)
        ref[:, axis * s:(axis + 1) * s] = torch.cat([zc.real, zc.imag], dim=-1)
    assert torch.allclose(rq.double(), ref, atol=1e-5)
    assert torch.equal(rq[:, 30:], q[:, 30:])  # the 2 leftover dims are not rotated


@pytest.mark.parametrize("n_registers", [0, 4])
def test_load_dinov2_layout(n_registers):
    m = tiny(n_registers=n_registers)
    x = frames(B=1, T=1)
    before = m.encode(x)
    g = torch.Generator().manual_seed(1)
    sd = {k: torch.randn(v.shape, generator=g) for k, v in m.encoder.state_dict().items()}
    sd["pos_embed"] = torch.randn(1, 1 + 4 * 4, 32, generator=g)  # pretrained on a 4x4 grid
    m.load_dinov2(sd)
    pe = m.encoder.pos_embed
    assert pe.shape == (1, 1 + 8 * 16, 32) and torch.equal(pe[:, 0], sd["pos_embed"][:, 0])  # CLS position kept
    ref = F.interpolate(sd["pos_embed"][:, 1:].reshape(1, 4, 4, 32).permute(0, 3, 1, 2), size=(8, 16),
                        mode="bicubic", align_corners=False).permute(0, 2, 3, 1).reshape(1, 128, 32)
    assert torch.allclose(pe[:, 1:], ref, atol=1e-6)
    assert torch.equal(m.encoder.blocks[0].attn.qkv.weight, sd["blocks.0.attn.qkv.weight"])
    assert not torch.allclose(m.encode(x), before)
    # the token layout by hand: [CLS + pos_0, registers, patches + pos_1..], patch tokens read after them
    enc = m.encoder
    xn = (x[:, 0] / 255 - m.img_mean) / m.img_std
    tok = enc.patch_embed["proj"](xn).flatten(2).transpose(1, 2) + enc.pos_embed[:, 1:]  # (1, 128, 32)
    regs = [enc.register_tokens] if n_registers else []
    tok = torch.cat([enc.cls_token + enc.pos_embed[:, :1], *regs, tok], dim=1)
    for block in enc.blocks:
        tok = block(tok)
    ref = enc.norm(tok)
    cls, patches = enc(xn)
    assert torch.allclose(cls, ref[:, 0], atol=1e-5)
    assert torch.allclose(m.encode(x), ref[:, 1 + n_registers:].reshape(1, 1, 8, 16, 32), atol=1e-5)
    assert not m.encoder.pos_embed.requires_grad  # still frozen after loading
    # a checkpoint with registers into a model without (or the reverse) names the key and the fix
    other = tiny(n_registers=4 - n_registers)
    with pytest.raises(ValueError, match="register_tokens"):
        other.load_dinov2(sd)
    with pytest.raises(ValueError, match="enc_dim=48"):
        tiny(enc_dim=48).load_dinov2(sd)


def test_checkpoint_roundtrip_and_mismatch():
    m = tiny("jepa-wm", adaln_init="small").eval()
    m.action_mean.fill_(0.5)
    m.action_std.fill_(2.0)
    ckpt = {"model": m.state_dict(), "model_config": dataclasses.asdict(m.cfg)}
    m2 = WorldModel.from_checkpoint(ckpt).eval()
    z, a = latents(m)
    assert torch.equal(m2.action_std, m.action_std) and torch.equal(m2.predict(z, a), m.predict(z, a))
    bad = {"model": ckpt["model"], "model_config": {**ckpt["model_config"], "pred_dim": 64}}
    with pytest.raises(ValueError, match=r"does not match(.|\n)*predictor\.in_proj\.weight"):
        WorldModel.from_checkpoint(bad)


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_forward_backward(variant):
    m = tiny(variant).train()
    z = m.embed(frames(T=4))
    a = torch.randn(2, 3, 3)
    loss = F.mse_loss(m.predict(z[:, :-1], a), z[:, 1:].detach())
    loss.backward()
    assert torch.isfinite(loss)
    pred = m.predictor
    assert pred.out_proj.weight.grad.abs().sum() > 0 and pred.in_proj.weight.grad.abs().sum() > 0
    if variant == "lewm":  # trained end to end
        assert m.encoder.blocks[0].attn.qkv.weight.grad.abs().sum() > 0
    if variant != "dino-wm":  # AdaLN-zero: only the gates get gradient at step 0, as initialize_weights says
        block = pred.blocks[0]
        assert block.adaLN_modulation[-1].weight.grad.abs().sum() > 0
        assert block.attn.qkv.weight.grad.abs().sum() == 0


def test_predictor_flops_match_torch_counter():
    for variant in VARIANTS:
        m = tiny(variant, pred_depth=2).eval()
        z, a = latents(m, B=2, T=3)
        with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:  # MATH: attention as bmm
            m.predict(z, a)
        assert counter.get_total_flops() == m.predictor_flops(2, 3), variant
        # the planner's calls (a shared prefix at batch 1, the last frame only) and a whole plan_rollout
        c, rope = m.cfg, variant != "dino-wm"  # dino-wm's ViT predictor has no RoPE
        n = c.latent_grid[0] * c.latent_grid[1]

        def fold(batch, T, n_shared):  # see below
            return rope * c.pred_depth * 2 * (2 * c.pred_dim) * c.pred_dim * (n_shared + batch * (T - n_shared)) * n
        for n_shared, last_only in ((1, False), (0, True), (2, True)):
            with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
                m.predict(z, a, n_shared, last_only)
            assert counter.get_total_flops() == m.predictor_flops(2, 3, n_shared, last_only), (variant, n_shared)
            # Without autograd, Attention folds RoPE's pair swap into the qkv matmul: 2P more output
            # rows for every token that enters a block (the shared frames once, the rows' own frames
            # per row), work that predictor_flops leaves out as it leaves out RoPE's elementwise work.
            with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
                m.predict(z, a, n_shared, last_only)
            assert counter.get_total_flops() == m.predictor_flops(2, 3, n_shared, last_only) + fold(2, 3, n_shared)
        zc, ac = latents(m, B=1, T=4)
        with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
            m.plan_rollout(zc, ac[:, :3], torch.randn(3, 6, 3))  # no_grad inside: folded
        assert counter.get_total_flops() == m.plan_rollout_flops(3, 6) + sum(fold(3, 4, max(0, 4 - j)) for j in range(1, 7))
        # a torch.compile'd predictor (plan.py --compile) is the same model: the same count (nothing
        # compiles until the wrapper is called, so this costs nothing)
        eager_count = m.plan_rollout_flops(3, 6)
        m.predictor = torch.compile(m.predictor)
        assert m.plan_rollout_flops(3, 6) == eager_count, variant


def test_rollout_windows_and_batched_equals_loop():
    m = tiny(adaln_init="small").eval()
    z, _ = latents(m, B=1, T=4)
    g = torch.Generator().manual_seed(2)
    a_ctx, fut = torch.randn(1, 3, 3, generator=g), torch.randn(5, 8, 3, generator=g)
    with torch.no_grad():
        out = m.rollout(z, a_ctx, fut)  # batch-1 context broadcast over 5 candidates
        loop = torch.cat([m.rollout(z, a_ctx, fut[i:i + 1]) for i in range(5)])
        assert out.shape == (5, 8, 2, 4, 8) and torch.allclose(out, loop, atol=1e-5)
        # steps 1 and 2 by hand (Eqs. 20-22): window + its actions, the last action leaving the last frame
        zb, ab = z.expand(5, -1, -1, -1, -1), a_ctx.expand(5, -1, -1)
        s1 = m.predict(zb, torch.cat([ab, fut[:, :1]], 1))[:, -1]
        s2 = m.predict(torch.cat([zb[:, 1:], s1[:, None]], 1), torch.cat([ab[:, 1:], fut[:, :2]], 1))[:, -1]
        assert torch.allclose(out[:, 0], s1, atol=1e-6) and torch.allclose(out[:, 1], s2, atol=1e-5)
        first = torch.randn(5, 2, 4, 8)
        assert torch.equal(m.rollout(z, a_ctx, fut, first_pred=first)[:, 0], first)


@pytest.mark.parametrize("variant,residual", [(v, False) for v in VARIANTS] + [("ad-e2e-jepa", True)])
def test_plan_rollout_equals_rollout(variant, residual):
    """The planner's savings (shared frames once at batch 1 as a KV cache, last frame only) change
    no number: in float64 plan_rollout equals rollout, over F = 8 > K+1 steps (every n_shared 3..0)."""
    m = tiny(variant, adaln_init="small", pred_residual=residual, pred_depth=2).double().eval()
    z, a = latents(m, B=1, T=4, seed=3)
    z, a = z.double(), a.double()
    fut = torch.randn(6, 8, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    with torch.no_grad():
        ref, fast = m.rollout(z, a[:, :3], fut), m.plan_rollout(z, a[:, :3], fut)
        assert fast.shape == ref.shape == (6, 8, *m.cfg.latent_grid, m.cfg.latent_dim)
        assert torch.allclose(fast, ref, rtol=0, atol=1e-10) and ref[:, -1].std() > 0.1
        # predict itself: rows that share their first 2 frames -> the outputs of frames 2.. / of the last
        zb = torch.cat([z.expand(6, -1, -1, -1, -1)[:, :2], torch.randn(6, 2, *z.shape[2:], dtype=torch.float64)], 1)
        ab = torch.cat([a.expand(6, -1, -1)[:, :2], fut[:, :2]], 1)
        full = m.predict(zb, ab)
        assert torch.allclose(m.predict(zb, ab, n_shared=2), full[:, 2:], atol=1e-10)
        assert torch.allclose(m.predict(zb, ab, last_only=True), full[:, -1:], atol=1e-10)
    with pytest.raises(ValueError, match="ONE context"):
        m.plan_rollout(z.expand(2, -1, -1, -1, -1), a[:, :3], fut[:2])


@pytest.mark.parametrize("variant", ["ad-e2e-jepa", "jepa-wm"])
def test_grouped_shared_context_rollout_equals_rollout(variant):
    """train.py's ranking term: G samples' contexts, each shared by its M wrong futures (rows g*M ..
    g*M+M-1). With shared_context each group's context frames run once, with gradients: in float64
    the values and every gradient (weights and latents, truncated backprop) are those of rollout()."""
    m = tiny(variant, adaln_init="small", pred_depth=2).double()
    G, M = 3, 2
    z, a = latents(m, B=G, T=4, seed=5)
    z, a = z.double().requires_grad_(True), a.double()
    fut = torch.randn(G * M, 8, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    outs = []
    for shared in (False, True):
        m.zero_grad()
        out = m.rollout(z, a[:, :3], fut, tbptt=True, shared_context=shared)     # (G*M, 8, h, w, d)
        gz, = torch.autograd.grad((out * torch.linspace(-1, 2, out.numel()).view_as(out).double()).sum(), z)
        outs.append((out.detach(), gz, [p.grad.clone() if p.grad is not None else None for p in m.parameters()]))
    # rollout's own reference: one context per row (repeat_interleave), no sharing
    ref = m.rollout(z.repeat_interleave(M, 0), a[:, :3].repeat_interleave(M, 0), fut)
    (o0, g0, p0), (o1, g1, p1) = outs
    assert torch.allclose(o0, ref, atol=1e-12) and o0[:, -1].std() > 0.1
    torch.testing.assert_close(o1, o0, rtol=0, atol=1e-10)
    torch.testing.assert_close(g1, g0, rtol=0, atol=1e-10)
    assert g0.abs().max() > 0
    for a0, a1 in zip(p0, p1):
        assert (a0 is None) == (a1 is None)
        if a0 is not None:
            torch.testing.assert_close(a1, a0, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="dividing"):
        m.rollout(z[:2], a[:2, :3], fut[:5])


def test_rollout_tbptt():
    m = tiny(adaln_init="small").eval()
    z, a = latents(m, B=2, T=4)
    z.requires_grad_(True)
    fut = torch.randn(2, 4, 3)
    full, tb = m.rollout(z, a[:, :3], fut), m.rollout(z, a[:, :3], fut, tbptt=True)
    assert torch.allclose(full, tb)
    for j in range(4):
        g_full = torch.autograd.grad(full[:, j].sum(), z, retain_graph=True)[0]
        g_tb = torch.autograd.grad(tb[:, j].sum(), z, retain_graph=True, allow_unused=True)[0]
        assert g_full.abs().sum() > 0
        if j == 0:
            assert torch.allclose(g_tb, g_full)
        else:  # Eq. 21: the window is detached before every later call
            assert g_tb is None or g_tb.abs().sum() == 0
    # ... while each step keeps its gradient through its own predictor call
    assert torch.autograd.grad(tb[:, 3].sum(), m.predictor.out_proj.weight)[0].abs().sum() > 0


def test_errors_say_how_to_fix():
    m = tiny()
    with pytest.raises(ValueError, match=r"\(B, T, 3, 64, 128\).*img_h"):
        m.encode(torch.zeros(1, 2, 3, 32, 128, dtype=torch.uint8))
    with pytest.raises(ValueError, match="expected frames"):
        m.encode(torch.zeros(1, 2, 4, 64, 128, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        m.encode(torch.full((1, 1, 3, 64, 128), 255.0))
    with pytest.raises(ValueError, match="ad-e2e-jepa, jepa-wm, dino-wm, lewm"):
        ModelConfig(variant="dreamer")
    z, a = latents(m, T=5)
    with pytest.raises(ValueError, match="frames"):
        m.predict(z, a)
