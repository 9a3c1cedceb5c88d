"""
Tests for sigreg.py against independent references: the closed-form values of the Epps-Pulley
statistic (REFERENCE.md, "SIGReg"), a direct float64 numpy transcription of the formula, and a
2-process gloo run (CPU) against the single-process value and gradient on the full batch.
Run: python -m pytest -q tests/test_sigreg.py
"""

import math
import os
import socket
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # repo root, for `import sigreg`
from sigreg import SIGReg, epps_pulley_weights  # noqa: E402


def unit_directions(D, M, seed):
    u = torch.randn(D, M, generator=torch.Generator().manual_seed(seed))
    return u / u.norm(dim=0, keepdim=True)  # (D, M)


def test_weights():
    t, w = epps_pulley_weights()
    assert t.shape == w.shape == (17,) and t[1].item() == pytest.approx(0.1875)
    expected_head = [0.1875, 0.368466, 0.349538, 0.320129]
    assert w[:4].tolist() == pytest.approx(expected_head, rel=1e-5)
    assert w[-2:].tolist() == pytest.approx([0.007184, 0.002083], rel=1e-4)  # 6 printed digits
    assert w.sum().item() == pytest.approx(2.49967, rel=1e-5)
    # The module uses the same numbers, and .to() carries them (they are buffers).
    assert torch.equal(SIGReg().weights, w)


def test_zero_input_is_exact_and_has_no_gradient():
    # Collapse: ECF = 1 at every knot, so T = N * sum_k w_k (1 - phi_k)^2 = 0.402048 * N, and
    # d/dx of cos(tx) and sin(tx)^2 both vanish at x = 0: SIGReg cannot push zeros apart.
    B = 128
    z = torch.zeros(3, B, 8, requires_grad=True)
    loss = SIGReg(num_directions=32)(z, generator=torch.Generator().manual_seed(0))
    loss.backward()
    assert loss.item() == pytest.approx(0.402048 * B, rel=1e-5)  # 51.462
    assert torch.count_nonzero(z.grad) == 0


def test_standard_gaussian_floor():
    # Under H0 E[T] = sum_k w_k (1 - exp(-t_k^2)) = 1.0525 for any N. One call with
    # L=64, B=128, D=16, M=256 has std 0.021 over 40 seeds (measured); the mean of 4 calls has
    # std ~0.011, so the 0.05 tolerance is ~5 sigma, while a wrong N scaling or a missing
    # weight would move it far more.
    sigreg = SIGReg(num_directions=256)
    g = torch.Generator().manual_seed(0)
    vals = [sigreg(torch.randn(64, 128, 16, generator=g), generator=g).item() for _ in range(4)]
    assert np.mean(vals) == pytest.approx(1.0525, abs=0.05)


@pytest.mark.parametrize(
    "std, slope, floor, tol32, tol256",
    # E[T] = N sum w (psi - phi)^2 + sum w (1 - psi^2), psi(t) = exp(-std^2 t^2 / 2).
    # Tolerances are ~4-5x the std of one call measured over 30 seeds at L=32, D=16, M=256:
    # std 2: 0.13 (B=32), 0.27 (B=256); std 0.5: 0.05 (B=32), 0.13 (B=256).
    [(2.0, 0.23609, 1.664, 0.6, 1.2), (0.5, 0.15119, 0.4535, 0.25, 0.6)],
)
def test_wrong_scale_grows_linearly_with_batch(std, slope, floor, tol32, tol256):
    sigreg = SIGReg(num_directions=256)
    g = torch.Generator().manual_seed(1)
    for B, tol in [(32, tol32), (256, tol256)]:
        value = sigreg(std * torch.randn(32, B, 16, generator=g), generator=g).item()
        assert value == pytest.approx(slope * B + floor, abs=tol), (std, B)


def test_matches_direct_formula_and_group_mean():
    L, B, D, M = 5, 12, 6, 7
    z = torch.randn(L, B, D, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    u = unit_directions(D, M, seed=3).double()
    sigreg = SIGReg(num_directions=M)
    batched = sigreg(z, directions=u)
    # Independent transcription: complex ECF, per group and direction, in float64 numpy.
    t = np.linspace(0, 3, 17)
    w = np.where((t == 0) | (t == 3), 1.0, 2.0) * 0.1875 * np.exp(-t**2 / 2)
    ref = []
    for l in range(L):
        for m in range(M):
            x = z[l].numpy() @ u[:, m].numpy()  # (B,)
            ecf = np.exp(1j * np.outer(t, x)).mean(axis=1)  # (K,)
            ref.append(B * np.sum(w * np.abs(ecf - np.exp(-t**2 / 2)) ** 2))
    assert batched.item() == pytest.approx(np.mean(ref), rel=1e-6)
    # Groups are independent: one (L, B, D) call == mean of L single-group calls.
    looped = torch.stack([sigreg(z[l : l + 1], directions=u) for l in range(L)]).mean()
    assert batched.item() == pytest.approx(looped.item(), rel=1e-10)


def test_input_checks_and_dtypes():
    sigreg = SIGReg(num_directions=8)
    with pytest.raises(ValueError, match=r"\(L, B, D\)"):
        sigreg(torch.randn(16, 4))  # (B, D) without the group axis
    with pytest.raises(ValueError, match="B >= 2"):
        sigreg(torch.randn(3, 1, 4))
    with pytest.raises(ValueError, match=r"\(D, M\)"):
        sigreg(torch.randn(3, 8, 4), directions=torch.randn(5, 8))
    out = sigreg(torch.randn(3, 8, 4).bfloat16())
    assert out.dtype == torch.float32 and out.dim() == 0


def test_autocast_does_not_lower_its_precision():
    # Inside a bf16 autocast region (train.py's GPU training step) the value and the gradient
    # must be the float32 ones: autocast would otherwise run the projection matmul in bf16
    # (a ~4e-4 relative change of the value here, measured before the fix).
    z = (1.5 * torch.randn(40, 64, 32, generator=torch.Generator().manual_seed(0))).requires_grad_()
    out32 = SIGReg(num_directions=256)(z, generator=torch.Generator().manual_seed(1))
    (g32,) = torch.autograd.grad(out32, z)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out_ac = SIGReg(num_directions=256)(z, generator=torch.Generator().manual_seed(1))
    (g_ac,) = torch.autograd.grad(out_ac, z)
    assert out_ac.dtype == torch.float32
    torch.testing.assert_close(out_ac, out32, rtol=1e-6, atol=0)
    torch.testing.assert_close(g_ac, g32, rtol=1e-5, atol=1e-9)


def test_sgd_pulls_scale_toward_one():
    # Embeddings with std 3; a learnable scale should shrink them to std ~1 (measured: 0.99
    # after 10 steps at lr 1e-3, loss 67 -> ~1.1, the Gaussian floor).
    x = 3 * torch.randn(8, 128, 16, generator=torch.Generator().manual_seed(4))
    scale = torch.nn.Parameter(torch.ones(()))
    opt = torch.optim.SGD([scale], lr=1e-3)
    sigreg, g = SIGReg(num_directions=64), torch.Generator().manual_seed(5)
    losses = []
    for _ in range(10):
        loss = sigreg(scale * x, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10
    assert abs((scale * x).std().item() - 1.0) < 0.1


# ---- distributed: 2 CPU processes over gloo on loopback == 1 process on the full batch ----

L_, B_, D_, M_ = 4, 16, 8, 32  # groups, global batch (split in two), dim, directions


def full_batch():
    return torch.randn(L_, B_, D_, generator=torch.Generator().manual_seed(6))


def _ddp_worker(rank, world_size, port, out_dir):
    import torch.distributed as dist

    # One intra-op thread per process: 2 processes on 2 cores, and with the default thread
    # pool a worker aborted at interpreter exit ("terminate called without an active
    # exception") in ~1 of 30 runs on torch 2.13 CPU; 0 of 40 with this line.
    torch.set_num_threads(1)
    if os.path.exists("/sys/class/net/lo"):
        os.environ["GLOO_SOCKET_IFNAME"] = "lo"  # keep gloo on loopback
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                            world_size=world_size)
    try:
        sigreg = SIGReg(num_directions=M_)
        with pytest.raises(ValueError, match="generator"):
            sigreg(full_batch())  # global RNG differs per rank: refused
        h = B_ // world_size
        shard = full_batch()[:, rank * h : (rank + 1) * h].clone().requires_grad_(True)
        scale = torch.nn.Parameter(torch.tensor(1.5))  # a shared "model" parameter
        loss = sigreg(scale * shard, generator=torch.Generator().manual_seed(7))  # "step 7"
        loss.backward()
        # What DDP does to parameter gradients: average over ranks.
        dist.all_reduce(scale.grad)
        scale.grad /= world_size
        torch.save({"loss": loss.detach(), "shard_grad": shard.grad, "scale_grad": scale.grad},
                   os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


def test_distributed_matches_single_process(tmp_path):
    with socket.socket() as s:  # a free loopback port
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    world_size = 2
    torch.multiprocessing.spawn(_ddp_worker, args=(world_size, port, str(tmp_path)),
                                nprocs=world_size)

    z = full_batch().requires_grad_(True)
    scale = torch.nn.Parameter(torch.tensor(1.5))
    loss = SIGReg(num_directions=M_)(scale * z, generator=torch.Generator().manual_seed(7))
    loss.backward()
    h = B_ // world_size
    for rank in range(world_size):
        r = torch.load(tmp_path / f"rank{rank}.pt")
        assert r["loss"].item() == pytest.approx(loss.item(), rel=1e-5)
        # The autograd-aware all_reduce hands every rank W * dT/dz_shard (see sigreg.py); after
        # DDP's 1/W averaging that is exactly the full-batch gradient, checked on the parameter.
        shard_grad = z.grad[:, rank * h : (rank + 1) * h]
        torch.testing.assert_close(r["shard_grad"] / world_size, shard_grad, rtol=1e-5,
                                   atol=1e-6)
        assert r["scale_grad"].item() == pytest.approx(scale.grad.item(), rel=1e-5)
    assert not math.isclose(scale.grad.item(), 0.0, abs_tol=1e-3)  # a non-trivial gradient


def test_fused_trig_sums_match_reference():
    from sigreg import _TrigSums, trig_sums_reference, epps_pulley_weights
    g = torch.Generator().manual_seed(0)
    t, _ = epps_pulley_weights()
    x = torch.randn(3, 16, 8, generator=g, dtype=torch.float64, requires_grad=True)
    up = torch.randn(2, 3, 8, 17, generator=g, dtype=torch.float64)
    a = _TrigSums.apply(x, t.double())
    b = trig_sums_reference(x, t.double())
    assert torch.allclose(a, b, atol=1e-10)
    ga, = torch.autograd.grad((a * up).sum(), x)
    gb, = torch.autograd.grad((b * up).sum(), x)
    assert torch.allclose(ga, gb, atol=1e-10)
    assert torch.autograd.gradcheck(lambda v: _TrigSums.apply(v, t.double()), (x[:1, :4, :2].detach().requires_grad_(),))


def test_trig_sums_shortcuts_keep_the_plain_loops_bits():
    # _TrigSums fills in the knot t_0 = 0 instead of computing it when told (t0_is_zero, as SIGReg
    # does) and writes its backward's products into buffers; the loop below computes every knot as the formulas read (trig_sums_reference sums
    # its (L, B, M, K) tensor in another order, so it is equal only to rounding). Same bits: the sums,
    # the gradient (compared as integers, so a -0 against a +0 would fail) and SIGReg's value.
    from sigreg import _TrigSums, epps_pulley_weights
    g = torch.Generator().manual_seed(0)
    t, w = epps_pulley_weights()
    x = 1.5 * torch.randn(10, 16, 8, generator=g)                           # float32, as in training
    x[:, :, 0] = -x[:, :, 0].abs()              # a direction with every sample < 0: sin(0 x) sums to -0
    up = torch.randn(2, 10, 8, 17, generator=g)                             # the incoming gradient
    plain, gx_plain = torch.empty(2, 10, 8, 17), torch.zeros_like(x)
    for k in range(len(t)):
        tx = x * t[k]                                                       # (L, B, M)
        plain[0, ..., k], plain[1, ..., k] = tx.cos().sum(1), tx.sin().sum(1)
        gx_plain += t[k] * (up[1, :, None, :, k] * tx.cos() - up[0, :, None, :, k] * tx.sin())
    assert t[0] == 0 and SIGReg().t0_is_zero
    for rows, t0_is_zero in ((10, True), (3, True), (3, False)):
        xr = x.clone().requires_grad_()
        y = _TrigSums.apply(xr, t, rows, t0_is_zero)
        gx, = torch.autograd.grad((y * up).sum(), xr)
        assert torch.equal(y, plain) and torch.equal(gx.view(torch.int32), gx_plain.view(torch.int32))
        # SIGReg's statistic from either: N sum_k w_k ((ECF_re - phi)^2 + ECF_im^2), averaged
        stat = [(16 * ((s[0] / 16 - torch.exp(-0.5 * t ** 2)) ** 2 + (s[1] / 16) ** 2) * w).sum(-1).mean()
                for s in (y.detach(), plain)]
        assert torch.equal(stat[0].view(torch.int32), stat[1].view(torch.int32))


def test_trig_sums_in_cache_sized_chunks_are_bit_identical():
    # _TrigSums runs over chunks of groups on a CPU (sigreg.group_chunk): the same arithmetic on
    # every element in the same order, so any chunk size gives the same bits, values and gradients.
    from sigreg import _TrigSums, epps_pulley_weights, group_chunk
    g = torch.Generator().manual_seed(0)
    t, _ = epps_pulley_weights()
    x = torch.randn(10, 16, 8, generator=g, requires_grad=True)              # float32, as in training
    up = torch.randn(2, 10, 8, 17, generator=g)
    outs = []
    for rows in (10, 3, 1):                                                  # whole, uneven chunks, one group
        y = _TrigSums.apply(x, t, rows)
        outs.append((y.detach(), *torch.autograd.grad((y * up).sum(), x)))
    for y, gx in outs[1:]:
        assert torch.equal(y, outs[0][0]) and torch.equal(gx, outs[0][1])
    assert group_chunk(torch.zeros(40, 64, 256)) == 8 and group_chunk(torch.zeros(2, 1024, 1024)) == 1
