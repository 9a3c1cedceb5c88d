"""train.py: the loss equations, truncated backprop, a short run, resume, and 2-process DDP."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import data as D
import forkrun
import train as TR
from model import SIZES, ModelConfig, WorldModel

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
K, F = TR.K, TR.F


class FakeModel(torch.nn.Module):
    """A 'predictor' with known errors: it predicts z_{j+1} = z_j + 1 + 0.1 * a_j[0]. With
    z_t = t and a_j[0] = j (the absolute time index), frame j's one-step error is 0.1 * j."""

    def __init__(self):
        super().__init__()
        self.cfg = ModelConfig(variant="jepa-wm")

    def predict(self, z, a, n_shared=0, last_only=False, groups=1):
        out = z + 1 + 0.1 * a[..., 0][..., None, None, None]
        return out[:, -1:] if last_only else out[:, n_shared:]         # WorldModel.predict's planner outputs

    rollout = WorldModel.rollout


def test_rollout_loss_matches_hand_computation():
    T = K + 1 + F
    z = torch.arange(T, dtype=torch.float64).view(1, T, 1, 1, 1)       # z_t = t
    a = torch.zeros(1, T - 1, 3, dtype=torch.float64)
    a[0, :, 0] = torch.arange(T - 1)                                    # a_j[0] = j
    loss, terms, parts = TR.rollout_loss(FakeModel(), z, a, z, return_parts=True)
    # Teacher forcing: window 0 covers frames 0..K (errors 0.1*j), window k's last frame is K+k.
    L0 = np.mean([(0.1 * j) ** 2 for j in range(K + 1)])
    Lk = [(0.1 * (K + k)) ** 2 for k in range(1, F)]
    tf = ((K + 1) * L0 + sum(Lk)) / (K + F)                             # App. Eq. 18
    assert abs(parts["tf"].item() - tf) < 1e-12
    # Autoregressive: errors accumulate, zhat_{t+k} - z_{t+k} = sum_{j=K}^{K+k-1} 0.1 j.
    ar = [sum(0.1 * j for j in range(K, K + k)) ** 2 for k in range(2, F + 1)]
    assert np.allclose([x.item() for x in parts["ar"]], ar)
    assert abs(loss.item() - (tf + sum(ar)) / F) < 1e-12                 # Eq. 12: the 1/F


def tiny_model_and_window(B, seed=0, requires_grad=False):
    """A one-block float64 world model and random latents z (B, K+1+F, h, w, d) and actions
    a (B, K+F, 3): the inputs of the rollout-phase losses."""
    torch.manual_seed(seed)
    cfg = ModelConfig(enc_dim=32, enc_depth=1, enc_heads=2, pred_dim=32, pred_depth=1, pred_heads=2,
                      adaln_init="small")
    m = WorldModel(cfg).double()
    h, w = cfg.latent_grid
    z = torch.randn(B, K + 1 + F, h, w, cfg.latent_dim, dtype=torch.float64, requires_grad=requires_grad)
    return m, z, torch.randn(B, K + F, 3, dtype=torch.float64)


def test_truncated_backprop():
    m, z, a = tiny_model_and_window(2, requires_grad=True)
    _, _, parts = TR.rollout_loss(m, z, a, z.detach(), return_parts=True)
    for k in (3, F):                    # a later rollout term: L_k with k >= 2
        g, = torch.autograd.grad(parts["ar"][k - 2], z, retain_graph=True)
        # it flows through its own predictor call only, whose input window is detached: no
        # gradient reaches the context latents through the earlier calls
        assert g[:, :K + 1].abs().max().item() == 0.0
    g, = torch.autograd.grad(parts["L"][0], z, retain_graph=True)
    assert g[:, :K + 1].abs().max().item() > 0       # the teacher-forced term does reach them


@pytest.mark.parametrize("H", [F, 3, "final"])
def test_ranking_loss_batched_equals_a_loop_by_hand(H):
    """The batched ranking term against one rollout per (sample, candidate) and the softmax,
    the near-duplicate mask (numpy poses) and the temperature computed one by one. With a
    horizon H < F the loop still rolls out all F steps and keeps the first H costs: the
    shortened rollout must give the same terms; "final" (--rank-final) keeps the last one."""
    final = H == "final"
    B, M, temp = 5, 3, 0.2
    m, z, a = tiny_model_and_window(B)
    a[..., 0] = a[..., 0].abs() * 3                                    # metres forward per step
    a[..., 2] *= 0.1
    a[1, K:] = a[2, K:] + 1e-3                                         # sample 2 is a near-duplicate of 1's future
    _, _, parts = TR.rollout_loss(m, z, a, z, return_parts=True)
    neg = TR.rank_negatives(a[:, K:], M - 1, 1, torch.Generator().manual_seed(0))   # 2 in-batch, 1 hard
    loss, kept = TR.ranking_loss(m, z, a, z, parts["z_ar"], neg, temp, horizon=F if final else H, final_only=final)
    cost = np.zeros((B, 1 + M, F)); keep = np.ones((B, 1 + M, F), bool)
    for b in range(B):
        for j in range(1 + M):
            fut = a[b, K:] if j == 0 else neg[b, j - 1]                           # (F, 3)
            if 0 < j < M:
                assert torch.equal(fut, a[(b + j) % B, K:])                       # the in-batch ones
            zh = m.rollout(z[b:b + 1, :K + 1], a[b:b + 1, :K], fut[None])[0]      # (F, h, w, d)
            cost[b, j] = (zh - z[b, K + 1:]).pow(2).flatten(1).mean(1).detach().numpy()
            if j:
                d = D.poses_from_actions(fut.numpy()) - D.poses_from_actions(a[b, K:].numpy())
                keep[b, j] = ~((np.hypot(d[:, 0], d[:, 1]) < 1.0) & (np.abs(D.wrap_angle(d[:, 2])) < 0.1))
    assert not keep[1, 1].all() and keep[1, 1, 0] == False             # the duplicate is left out
    ks = slice(F - 1, F) if final else slice(0, H)                    # the horizons the term covers
    cost, keep = cost[..., ks], keep[..., ks]
    tau = temp * cost[:, 0].mean(0)                                    # (H,)
    want = []
    for b in range(B):
        for k in range(cost.shape[-1]):
            lg = -cost[b, keep[b, :, k], k] / tau[k]                   # j = 0 comes first
            want.append(-(lg[0] - np.log(np.exp(lg).sum())))
    assert abs(loss.item() - np.mean(want)) < 1e-9
    assert abs(kept - keep[:, 1:].mean()) < 1e-6                       # a float32 mean


def test_rank_final_has_the_gradient_of_the_full_terms_last_horizon():
    """--rank-final runs the negatives' first F-1 predictor calls without autograd. With the
    truncated backprop no gradient went through them anyway, so the weights' gradient must be
    that of the full term's k = F summand, computed here from the rollout with gradient."""
    B, M, temp = 4, 2, 0.2
    m, z, a = tiny_model_and_window(B, seed=1)
    a[..., 0] = a[..., 0].abs() * 3
    neg = TR.rank_negatives(a[:, K:], M)

    def grads(final):
        m.zero_grad()
        _, _, parts = TR.rollout_loss(m, z, a, z, return_parts=True)
        if final:
            loss, _ = TR.ranking_loss(m, z, a, z, parts["z_ar"], neg, temp, final_only=True)
        else:                                       # the k = F summand, from the full rollouts
            z_neg = m.rollout(z[:, :K + 1], a[:, :K], neg.flatten(0, 1), tbptt=True)[:, -1]   # (B*M, h, w, d)
            z_all = torch.cat([parts["z_ar"][:, -1:], z_neg.unflatten(0, (B, M))], 1)        # (B, 1+M, h, w, d)
            cost = (z_all - z[:, None, K + F]).pow(2).flatten(2).mean(-1)                   # (B, 1+M)
            loss = -torch.log_softmax(-cost / (temp * cost[:, 0].mean().detach()), 1)[:, 0].mean()
        loss.backward()
        return loss.item(), torch.cat([p.grad.flatten() for p in m.predictor.parameters()])

    (l_f, g_f), (l_w, g_w) = grads(True), grads(False)
    assert abs(l_f - l_w) < 1e-12 and g_w.abs().max() > 0
    assert torch.allclose(g_f, g_w, rtol=1e-9, atol=1e-12)


def test_hard_negatives_scale_the_path_and_turn_the_heading():
    """A hard negative is the real path scaled by s (every position times s, headings kept) with
    a constant extra heading change d per step: at d = 0 a similarity transform, so positions
    scale exactly; the heading at step k is off by k * d."""
    fut = torch.randn(6, F, 3, dtype=torch.float64)
    neg = TR.rank_negatives(fut, 0, 4, torch.Generator().manual_seed(1))                # (6, 4, F, 3)
    s = neg[..., 0] / fut[:, None, :, 0]                                                # one s per path
    assert torch.allclose(s, s[..., :1].expand_as(s)) and s.min() >= 0.6 and s.max() <= 1.4
    assert torch.allclose(neg[..., 1], fut[:, None, :, 1] * s)
    d = neg[..., 2] - fut[:, None, :, 2]
    assert torch.allclose(d, d[..., :1].expand_as(d)) and d.abs().max() <= 0.06
    flat = torch.cat([neg[..., :2], fut[:, None, :, 2:].expand(-1, 4, -1, -1)], -1)   # d removed
    want = D.poses_from_actions(fut.numpy())[:, None, :, :2] * s[..., :1, None].numpy()
    assert np.allclose(D.poses_from_actions(flat.numpy())[..., :2], want)
    got = D.poses_from_actions(neg.numpy())[..., 2] - D.poses_from_actions(fut.numpy())[:, None, :, 2]
    assert np.allclose(D.wrap_angle(got - d.cumsum(-1).numpy()), 0)
    # yaw = 0 (--rank-hard-yaw 0): the real path scaled in length alone, every heading kept, so the
    # poses are the real ones with their positions times s
    neg0 = TR.rank_negatives(fut, 0, 4, torch.Generator().manual_seed(1), yaw=0.0)
    assert torch.equal(neg0[..., :2], neg[..., :2]) and torch.equal(neg0[..., 2], fut[:, None, :, 2].expand(-1, 4, -1))
    assert np.allclose(D.poses_from_actions(neg0.numpy())[..., :2], want)
    # the default yaw draws d exactly as the runs made before --rank-hard-yaw existed did
    f32 = fut.float()
    g = torch.Generator().manual_seed(3)
    s_old = 0.6 + 0.8 * torch.rand(6, 4, 1, 1, generator=g)
    d_old = 0.12 * torch.rand(6, 4, 1, 1, generator=g) - 0.06
    old = torch.cat([f32[:, None, :, :2] * s_old, f32[:, None, :, 2:] + d_old], -1)
    assert torch.equal(TR.rank_negatives(f32, 0, 4, torch.Generator().manual_seed(3)), old)


def test_ranking_loss_closed_forms():
    """A predictor that ignores the action gives every candidate the same cost: the loss is
    log(1 + negatives kept); when every negative is the same trajectory, all are left out: 0."""
    T = K + 1 + F
    z = torch.randn(4, T, 1, 1, 1, dtype=torch.float64)
    a = torch.zeros(4, T - 1, 3, dtype=torch.float64)
    blind = FakeModel()                                                 # a[..., 0] = 0: no action effect
    loss, kept = TR.ranking_loss(blind, z, a, z, blind.rollout(z[:, :K + 1], a[:, :K], a[:, K:]),
                                 TR.rank_negatives(a[:, K:], 2), 0.1)
    assert loss.item() == 0.0 and kept == 0.0
    a[..., 1] = torch.arange(4, dtype=torch.float64).view(4, 1) * 2.0   # 2 m apart laterally, per step
    class Blind(FakeModel):
        def predict(self, z, a, n_shared=0, last_only=False, groups=1):
            return (z + 1)[:, -1:] if last_only else (z + 1)[:, n_shared:]
    blind = Blind()
    loss, kept = TR.ranking_loss(blind, z, a, z, blind.rollout(z[:, :K + 1], a[:, :K], a[:, K:]),
                                 TR.rank_negatives(a[:, K:], 2), 0.1)
    assert kept == 1.0 and abs(loss.item() - np.log(3)) < 1e-12


def free_port():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_train(data, out, *extra, nproc=1, fresh=False):
    """`python train.py` on the tiny data, forked from the tests' server (forkrun); with nproc > 1
    under torchrun, or with fresh=True in a new interpreter (a subprocess), one thread each."""
    args = ["--data", data, "--out", out, "--batch-size", "8", "--log-interval", "5", "--eval-interval", "1000",
            "--warmup-steps", "2", *extra]
    # --eval-interval 1000: validate (and checkpoint) only at the phase ends and at
    # --stop-at-step; each validation costs ~1.5 s on one thread, and no test reads the others.
    if nproc == 1 and not fresh:
        r = forkrun.run("train.py", *args)
    else:
        cmd = ([sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", "--master_addr=127.0.0.1",
                f"--master_port={free_port()}"] if nproc > 1 else [sys.executable]) + [os.path.join(ROOT, "train.py"), *args]
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"),
                           timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return r


def history(out, run):
    return torch.load(os.path.join(out, run, "ckpt.pt"), weights_only=False)


def test_batch_offsets_slide_along_the_window(tiny_data):
    """A sample taken `off` frames into a logged window is the window that starts `off` frames
    later in the same log (what the counterfactual windows' offsets 1..F-1 rely on)."""
    import data as D
    ds = D.Dataset(tiny_data, "train", load_frames=False)
    feats = torch.arange(ds.win.max() + 1).float()[:, None, None, None]     # frame index as "feature"
    w = np.flatnonzero(ds.log_id[:-5] == ds.log_id[5:])[:7]                # windows with 5 successors
    for off in (0, 1, 5):
        a = TR.make_batch(ds, feats, w, K + 2, "cpu", "ad-e2e-jepa", np.full(len(w), off))
        b = TR.make_batch(ds, feats, w + off, K + 2, "cpu", "ad-e2e-jepa")
        assert torch.equal(a["x"], b["x"]) and torch.allclose(a["a"], b["a"], atol=1e-9)


def test_mirrored_samples_flip_frames_features_and_motion(tiny_data):
    """--mirror: a mirrored sample reads the flipped frames' features (lewm: the flipped frames)
    and drives the mirrored path (poses (x, y, theta) -> (x, -y, -theta)); the others are as
    without the flag; and the mirror cache is the encoder's features of the flipped frames."""
    ds = D.Dataset(tiny_data, "train")
    n = ds.win.max() + 1
    feats = torch.arange(n).float()[:, None, None, None]                   # frame index as "feature"
    feats_flip = -1.0 - feats                                               # a different, known cache
    idx = np.argsort(-np.abs(ds.actions[:, :, 2]).sum(1))[:6]             # the most turning windows
    flip = np.array([True, False, True, True, False, False])
    T = K + 1 + F
    a = TR.make_batch(ds, feats, idx, T, "cpu", "ad-e2e-jepa", flip=flip, feats_flip=feats_flip)
    b = TR.make_batch(ds, feats, idx, T, "cpu", "ad-e2e-jepa")
    assert torch.equal(a["x"][~flip], b["x"][~flip]) and torch.equal(a["a"][~flip], b["a"][~flip])
    assert torch.equal(a["x"][flip], -1.0 - b["x"][flip])
    p, q = D.poses_from_actions(b["a"].double().numpy()), D.poses_from_actions(a["a"].double().numpy())
    assert np.allclose(q[flip], p[flip] * [1, -1, -1], atol=1e-5) and np.abs(p[flip][..., 1]).max() > 0.01
    fa = TR.make_batch(ds, None, idx, 2, "cpu", "lewm", flip=flip)["x"]    # (B, 2, 3, H, W) frames
    fb = TR.make_batch(ds, None, idx, 2, "cpu", "lewm")["x"]
    assert torch.equal(fa[flip], fb[flip].flip(-1)) and torch.equal(fa[~flip], fb[~flip])
    model = WorldModel(ModelConfig(img_h=ds.frames.shape[1], img_w=ds.frames.shape[2]))
    frames = ds.frames[:5]
    want = TR.encode_frames(model, np.ascontiguousarray(frames[:, :, ::-1]), "cpu")
    assert torch.allclose(TR.encode_frames(model, frames, "cpu", mirror=True), want, atol=1e-6)
    assert not torch.allclose(TR.encode_frames(model, frames, "cpu").flip(2), want, atol=1e-3)  # not equivariant


def test_lazy_frames_decode_on_demand_and_hit_the_same_feature_cache(tiny_data, tmp_path, script_error):
    """A split opened with load_frames=False (what train.py and transfer.py do) decodes the frames
    asked for, equal to the eager split's; encode_frames on it finds the cache the eager frames
    wrote (the same key, from every 97th frame), loads it memory-mapped with the same values,
    and without a cache encodes the same features chunk by chunk; a corrupt frame is named."""
    import shutil
    eager, lazy = D.Dataset(tiny_data, "train"), D.Dataset(tiny_data, "train", load_frames=False)
    assert lazy.frames is None and lazy.frame_shape == eager.frames.shape == eager.frame_shape
    idx = np.random.default_rng(0).integers(0, len(eager.frames), 9)
    assert np.array_equal(lazy.read_frames(idx), eager.frames[idx])
    model = WorldModel(ModelConfig(img_h=eager.frames.shape[1], img_w=eager.frames.shape[2]))
    cache = str(tmp_path / "cache")
    want = TR.encode_frames(model, eager.frames, "cpu", cache)             # computed, then cached
    got = TR.encode_frames(model, lazy, "cpu", cache)                      # the cache hit
    assert len(os.listdir(cache)) == 1 and torch.equal(got, want)
    assert torch.equal(TR.encode_frames(model, lazy, "cpu", chunk=7), TR.encode_frames(model, eager.frames, "cpu", chunk=7))
    # chunk 50 runs the encoder on sub-batches of 32 and 18 frames (encode_frames on a CPU): each
    # frame's features are those of the frame encoded alone
    alone = torch.cat([model.encode(torch.from_numpy(f).permute(2, 0, 1)[None]) for f in eager.frames[:50]])
    torch.testing.assert_close(TR.encode_frames(model, eager.frames[:50], "cpu", chunk=50), alone, rtol=1e-5, atol=1e-6)
    bad = str(tmp_path / "bad")
    shutil.copytree(tiny_data, bad)
    broken = D.Dataset(bad, "train", load_frames=False)
    with open(broken.frame_files[-1], "wb") as fh:
        fh.write(b"not a png")
    with pytest.raises(D.DataError, match="corrupt.*rebuild"):
        broken.read_frames([len(broken.frame_files) - 1])
    shutil.rmtree(os.path.join(bad, "cache"), ignore_errors=True)     # a cache miss decodes every frame
    err = script_error("train.py", "--data", bad, "--out", tmp_path / "runs", "--max-steps", "1")
    assert "corrupt" in err and broken.frame_files[-1] in err and "--force" in err


def test_short_run_lowers_loss(tiny_data, tmp_path, parallel):
    # Alongside, the same run in a new interpreter: the tests' forked runs (forkrun) are what
    # `python train.py` is, to the last bit of every loss and weight.
    out, args = str(tmp_path), ["--max-steps", "30", "--lr", "3e-3"]
    parallel(lambda: run_train(tiny_data, out, *args, "--name", "r"),
             lambda: run_train(tiny_data, out, *args, "--name", "fresh", fresh=True))
    a, b = history(out, "r"), history(out, "fresh")
    h = a["history"]
    first, last = np.mean([x["pred"] for x in h[:5]]), np.mean([x["pred"] for x in h[-5:]])
    assert last < 0.7 * first, (first, last)
    assert os.path.exists(os.path.join(out, "r", "curves.png"))
    assert [x["loss"] for x in h] == [x["loss"] for x in b["history"]]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k


def test_warm_start_equals_init_chain_and_resumes(tiny_data, tmp_path, script_error, parallel):
    """--rollout's warm start (single-step phase, then a fresh optimizer and schedule) equals
    a single-step run followed by a separate --rollout --init run; and a run interrupted twice,
    exactly at the phase boundary and then inside the rollout phase, resumes to the same losses
    and weights as the uninterrupted one (an interrupted run loses nothing but the time).
    The default --warm-batch-size, 16 (not the single-step default 64): the warm start is then
    `python train.py --batch-size 16`, its peak LR scaled to 1e-3 * sqrt(16/64) like that run's."""
    out = str(tmp_path)
    both = ["--rollout", "--warm-steps", "3", "--max-steps", "4"]
    # three independent chains of runs side by side: the uninterrupted run, the interrupted one up
    # to its second stop, and a single-step run with an --init run on top of it
    parallel(lambda: run_train(tiny_data, out, *both, "--name", "both"),
             lambda: (run_train(tiny_data, out, *both, "--name", "cut", "--stop-at-step", "3"),
                      run_train(tiny_data, out, *both, "--name", "cut", "--resume", "--stop-at-step", "5")),
             lambda: (run_train(tiny_data, out, "--max-steps", "3", "--batch-size", "16", "--warmup-steps", "100",
                                "--name", "single"),
                      run_train(tiny_data, out, "--rollout", "--max-steps", "4", "--lr", "3e-4", "--name", "chained",
                                "--init", os.path.join(out, "single", "ckpt.pt"))))
    # a stopped run has not finished: no train.json (reproduce.sh resumes it instead of skipping it)
    assert not os.path.exists(os.path.join(out, "cut", "train.json"))
    run_train(tiny_data, out, *both, "--name", "cut", "--resume")
    # resuming with another objective is refused, naming the flag
    assert "rank_weight" in script_error("train.py", "--data", tiny_data, "--out", out, "--batch-size", "8",
                                         "--warmup-steps", "2", *both, "--name", "cut", "--resume", "--rank-weight", "0")
    assert "mirror" in script_error("train.py", "--data", tiny_data, "--out", out, "--batch-size", "8",
                                    "--warmup-steps", "2", *both, "--name", "cut", "--resume", "--mirror", "0.5")
    assert "warm_batch_size" in script_error("train.py", "--data", tiny_data, "--out", out, "--batch-size", "8",
                                             "--warmup-steps", "2", *both, "--warm-batch-size", "32", "--name", "cut",
                                             "--resume")
    a, b, c = history(out, "both"), history(out, "cut"), history(out, "chained")
    assert a["config"]["warm_batch_size"] == 16 and history(out, "single")["config"]["batch_size"] == 16
    assert [x["phase"] for x in a["history"]] == ["warm"] * 3 + ["main"] * 4 and a["step"] == 7
    assert [x["loss"] for x in a["history"][3:]] == [x["loss"] for x in c["history"]]
    assert [x["loss"] for x in a["history"]] == [x["loss"] for x in b["history"]]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]) and torch.equal(v, c["model"][k]), k


def test_two_processes_match_one(tiny_data, tmp_path, parallel):
    # --mirror 0.5: the flip draws are global too (each rank takes its slice of them), so the
    # mirrored samples, their second feature cache and the flipped actions are covered as well
    out = str(tmp_path)
    args = ["--max-steps", "3", "--eval-interval", "3", "--mirror", "0.5"]
    parallel(lambda: run_train(tiny_data, out, *args, "--name", "one"),
             lambda: run_train(tiny_data, out, *args, "--name", "two", nproc=2))
    a, b = history(out, "one")["model"], history(out, "two")["model"]
    for k, v in a.items():
        assert torch.allclose(v, b[k], atol=2e-5, rtol=1e-4), k


def test_init_starts_from_another_runs_weights(tiny_data, tiny_ckpt, tmp_path, script_error, parallel):
    # A run with --init and a vanishing LR ends where the other run (the session's tiny
    # checkpoint) ended; the same run without --init starts from fresh weights (different);
    # a mismatched model is refused. The --init run (the paper's rollout loss alone, --rank-weight 0)
    # also serves as the plain reference of the default's ranking term below (the same weights,
    # batches and SIGReg directions).
    out, a_ckpt = str(tmp_path), tiny_ckpt
    # this test's three runs (b, c, and r for the ranking term below) are independent: side by side
    parallel(lambda: run_train(tiny_data, out, "--max-steps", "2", "--rollout", "--name", "b", "--lr", "1e-12",
                               "--init", a_ckpt, "--rank-weight", "0"),
             lambda: run_train(tiny_data, out, "--max-steps", "2", "--rollout", "--warm-steps", "0", "--name", "c",
                               "--lr", "1e-12", "--rank-weight", "0"),
             lambda: run_train(tiny_data, out, "--max-steps", "3", "--rollout", "--name", "r", "--lr", "1e-12",
                               "--init", a_ckpt, "--rank-negatives", "2", "--rank-every", "2"))
    a, b, c = torch.load(a_ckpt, weights_only=False)["model"], history(out, "b")["model"], history(out, "c")["model"]
    key = "predictor.out_proj.weight"
    # c is the seed-0 initialization the tiny checkpoint started from (2 steps at LR 1e-12 move
    # nothing); the checkpoint's 4 steps (LR still warming up) moved it by ~1e-4, far above the
    # 1e-8 within which b matches a: so b can only have its weights through --init
    assert torch.allclose(a[key], b[key], atol=1e-8) and not torch.allclose(a[key], c[key], atol=1e-6)
    assert history(out, "b")["config"]["init"] == a_ckpt
    # --rollout's default ranking term (weight 0.3, the last horizon alone) with --rank-every 2, at
    # the same vanishing LR (so the weights stay b's): the term is on the main phase's steps 0 and
    # 2 only; step 0's loss is b's plus 0.3 x the term, step 1's is b's (run r)
    hb, hr = history(out, "b")["history"], history(out, "r")["history"]
    assert (history(out, "r")["config"]["rank_weight"], history(out, "r")["config"]["rank_final"]) == (0.3, True)
    assert ["rank" in x for x in hr] == [True, False, True]
    assert np.isclose(hr[0]["loss"], hb[0]["loss"] + 0.3 * hr[0]["rank"], rtol=1e-5) and hr[0]["rank"] > 0.01
    assert np.isclose(hr[1]["loss"], hb[1]["loss"], rtol=1e-5)
    assert "pass --model ad-e2e-jepa" in script_error("train.py", "--model", "lewm", "--init", a_ckpt,
                                                      "--data", tiny_data, "--out", out, "--name", "d")
    assert "add --rollout" in script_error("train.py", "--warm-steps", "5", "--data", tiny_data, "--out", out, "--name", "e")
    assert "--warm-batch-size is the batch" in script_error("train.py", "--warm-batch-size", "32", "--data", tiny_data,
                                                             "--out", out, "--name", "e")
    # a run of the warm start until the forty-fifth session (3000 x 64), resumed without its flags:
    # refused, naming the flags that continue it
    run_train(tiny_data, out, "--rollout", "--warm-steps", "3000", "--warm-batch-size", "64", "--stop-at-step", "1",
              "--name", "old")
    msg = script_error("train.py", "--rollout", "--resume", "--data", tiny_data, "--out", out, "--name", "old",
                       "--batch-size", "8", "--warmup-steps", "2")
    assert f"warm_steps={TR.DEFAULT_WARM_STEPS}" in msg and "--warm-steps 3000 --warm-batch-size 64" in msg
    # one of the forty-fifth and forty-sixth sessions' default (8000 x 16, then batch 32): one message
    # names both settings that changed since, and both flags
    run_train(tiny_data, out, "--rollout", "--warm-steps", "8000", "--batch-size", "32", "--stop-at-step", "1",
              "--name", "old2")
    msg = script_error("train.py", "--rollout", "--resume", "--data", tiny_data, "--out", out, "--name", "old2",
                       "--warmup-steps", "2")
    assert (TR.DEFAULT_WARM_STEPS, TR.DEFAULT_ROLLOUT_BATCH) == (12000, 16)           # the README's default
    # --batch-size's defaults: 64 single-step, 16 for a rollout phase after trained weights (a warm
    # start or --init), 32 for the rollout loss from the first step
    assert [TR.default_batch(r, w, i) for r, w, i in ((False, None, None), (True, None, None), (True, 5, None),
                                                      (True, 0, "x/ckpt.pt"), (True, 0, None))] == [64, 16, 16, 16, 32]
    assert "batch_size=16, warm_steps=12000 but" in msg and "batch_size=32, warm_steps=8000:" in msg
    assert "(--warm-steps 8000: " in msg and "(--batch-size 32: " in msg
    # and one of the paper's rollout loss alone, --rollout's default until the ranking term (no warm start)
    run_train(tiny_data, out, "--rollout", "--warm-steps", "0", "--rank-weight", "0", "--stop-at-step", "1",
              "--name", "norank")
    msg = script_error("train.py", "--rollout", "--warm-steps", "0", "--resume", "--data", tiny_data, "--out", out,
                       "--name", "norank", "--batch-size", "8", "--warmup-steps", "2")
    assert "rank_weight=0.3" in msg and "(--rank-weight 0: the paper's rollout loss alone" in msg
    assert "--warm-steps 3000" not in msg


def test_init_on_other_data_keeps_the_init_action_statistics(tiny_ckpt, tmp_path, script_error, parallel):
    # Continuing on a larger dataset of the same world (README: 144 -> 288 maps): the weights
    # were trained on actions normalized by the init's statistics, so those travel with them,
    # even though the new data's own statistics differ; another image size is refused.
    out, a_ckpt = str(tmp_path), tiny_ckpt
    other, small = str(tmp_path / "other"), str(tmp_path / "small")

    def build_other_and_train():
        D.build_dataset(other, D.DataConfig.tiny(seed=1), workers=1, verbose=False)
        return run_train(other, out, "--max-steps", "2", "--name", "b", "--init", a_ckpt)
    # the other image size's dataset (data.py's CLI) is built alongside
    r, built = parallel(build_other_and_train,
                        lambda: forkrun.run("data.py", "--tiny", "--seed", "1", "--height", "32", "--width", "64",
                                            "--workers", "1", "--out", small))
    assert built.returncode == 0, built.stderr[-2000:]
    assert "trained on other data" in r.stdout
    a, b = torch.load(a_ckpt, weights_only=False)["model"], history(out, "b")["model"]
    own = torch.from_numpy(D.Dataset(other, "train", load_frames=False).actions.reshape(-1, 3)).float().mean(0)
    assert torch.equal(a["action_mean"], b["action_mean"]) and not torch.allclose(own, a["action_mean"], atol=1e-4)
    err = script_error("train.py", "--init", a_ckpt, "--data", small, "--out", out, "--name", "c")
    assert "32x64" in err and "same size" in err
    # the architecture comes with the --init weights: a flag asking for another width is refused
    err = script_error("train.py", "--init", a_ckpt, "--data", other, "--out", out, "--name", "d", "--pred-dim", "48",
                       "--max-steps", "1")
    assert "pred_dim" in err and "drop the flag" in err
    err = script_error("train.py", "--resume", "--init", a_ckpt, "--data", other, "--out", out, "--name", "b",
                       "--max-steps", "2", "--batch-size", "8", "--pred-dim", "48")
    assert "--resume" in err and "pred_dim" in err and "drop the flag" in err


def test_bad_flags(tiny_data, tmp_path, script_error):
    assert "unknown --model" in script_error("train.py", "--model", "nope", "--data", tiny_data)
    assert "conflicts" in script_error("train.py", "--model", "jepa-wm", "--no-sigreg", "--data", tiny_data)
    assert "--target-grad conflicts" in script_error("train.py", "--model", "lewm", "--target-grad", "--data", tiny_data)
    assert "cannot load an encoder" in script_error("train.py", "--encoder", tmp_path / "none.pt", "--data", tiny_data,
                                                    "--out", tmp_path)
    assert "no checkpoint" in script_error("train.py", "--resume", "--data", tiny_data, "--out", tmp_path)
    assert "add --rollout" in script_error("train.py", "--rank-weight", "0.1", "--data", tiny_data)
    assert "--rank-negatives 0" in script_error("train.py", "--rollout", "--rank-weight", "0.1", "--rank-negatives", "0",
                                                "--data", tiny_data)
    assert "--rank-horizon 9" in script_error("train.py", "--rollout", "--rank-weight", "0.1", "--rank-horizon", "9",
                                              "--data", tiny_data)
    assert "drop the flag or --rank-weight 0" in script_error("train.py", "--rollout", "--rank-weight", "0",
                                                              "--rank-horizon", "4", "--data", tiny_data)
    assert "add --rank-weight (--model lewm" in script_error("train.py", "--model", "lewm", "--rollout",
                                                             "--rank-every", "2", "--data", tiny_data)
    assert "--rank-every 0" in script_error("train.py", "--rollout", "--rank-weight", "0.1", "--rank-every", "0",
                                            "--data", tiny_data)
    assert "drop --rank-horizon" in script_error("train.py", "--rollout", "--rank-weight", "0.1", "--rank-final",
                                                 "--rank-horizon", "4", "--data", tiny_data)
    assert "--rank-final tunes the ranking term, which is off: add --rollout" in script_error(
        "train.py", "--rank-final", "--data", tiny_data)
    assert "this run has none: add --rank-hard N" in script_error("train.py", "--rollout", "--rank-hard-yaw", "0",
                                                                  "--data", tiny_data)
    assert "--rank-hard-yaw -0.1 is the hard negatives' largest heading offset per step: give a value >= 0" in script_error(
        "train.py", "--rollout", "--rank-hard", "1", "--rank-hard-yaw", "-0.1", "--data", tiny_data)
    assert "--mirror 1.5" in script_error("train.py", "--mirror", "1.5", "--data", tiny_data)
    assert "need a larger batch" in script_error("train.py", "--rollout", "--rank-weight", "0.1", "--rank-negatives",
                                                 "8", "--batch-size", "8", "--data", tiny_data)
    # SIGReg's statistic needs 2 samples per batch: a batch of 1 (either phase's) is refused before any step
    assert "--batch-size 1 must be at least 2 (SIGReg's statistic needs 2 samples): pass --batch-size 2" in \
        script_error("train.py", "--batch-size", "1", "--data", tiny_data, "--out", tmp_path)
    assert "--warm-batch-size 1 must be at least 2" in script_error("train.py", "--rollout", "--warm-batch-size", "1",
                                                                    "--data", tiny_data, "--out", tmp_path)


def test_the_ranking_term_is_on_for_the_rollout_phase_of_ad_e2e_jepa_alone():
    # --rollout adds the ranking term at the last horizon (README Training); the single-step
    # objective and the baselines keep their papers' objectives; --rank-weight 0 is the paper's
    # rollout loss alone; a horizon below F or --no-rank-final ranks at every horizon up to it
    def term(*argv):
        a = TR.parse_args(list(argv))
        return a.rank_weight, a.rank_final
    assert term("--rollout") == (TR.DEFAULT_RANK_WEIGHT, True) and TR.DEFAULT_RANK_WEIGHT > 0
    assert term() == term("--model", "jepa-wm", "--rollout") == term("--model", "lewm", "--rollout") == (0.0, False)
    assert term("--rollout", "--rank-weight", "0") == (0.0, False)
    assert term("--rollout", "--rank-horizon", "4") == term("--rollout", "--no-rank-final") == (TR.DEFAULT_RANK_WEIGHT, False)
    assert term("--rollout", "--rank-weight", "0.6", "--rank-every", "2") == (0.6, True)
    assert term("--model", "lewm", "--rollout", "--rank-weight", "0.3") == (0.3, True)


def test_action_ranking_counts_like_a_loop_by_hand(tiny_data):
    """The validation's action ranking runs each window's first K frames once for its n action
    swaps (n_shared, groups, last_only) in calls of whole windows; a loop by hand, one full
    predictor call per window, ranks the true action the same (float64: no near-ties). A random
    predictor with AdaLN-"small" blocks (AdaLN-zero's would start as the identity and ignore the
    context frames, which the shared computation is about)."""
    torch.manual_seed(0)
    m = WorldModel(ModelConfig(**{**SIZES["tiny"], "pred_depth": 2}, adaln_init="small")).eval()
    ds = D.Dataset(tiny_data, "train")
    feats = TR.encode_frames(m, ds.frames, "cpu").double()              # the frozen encoder in float32
    m = m.double()
    n = 40                                            # 1600 rows: calls of 1000 and 600 (25 and 15 windows)
    got = TR.action_ranking(m, ds, feats, "cpu", "ad-e2e-jepa", n=n, seed=3)
    b = TR.make_batch(ds, feats, np.random.default_rng(3).choice(len(ds), size=n, replace=False), K + 2, "cpu",
                      "ad-e2e-jepa")
    ranks = []
    with torch.no_grad():
        z = TR.latents(m, b["x"])                                       # (n, K+2, h, w, d)
        for i in range(n):
            a = b["a"][i].repeat(n, 1, 1)                               # (n, K+1, 3): window i's actions
            a[:, K] = b["a"][:, K]                                      # row j: a_t of window j
            pred = m.predict(z[i:i + 1, :K + 1].expand(n, -1, -1, -1, -1), a)[:, -1]
            d = (pred - z[i, K + 1]).pow(2).flatten(1).sum(1)           # (n,) distances to the real z_{t+1}
            ranks.append(int((d < d[i]).sum()))
    ranks = np.array(ranks)
    assert 0 < (ranks < 5).mean() < 1                                   # neither all nor none: the count is seen
    assert np.isclose(got["act_hit1"], (ranks < 1).mean() * 100) and np.isclose(got["act_hit5"], (ranks < 5).mean() * 100)
