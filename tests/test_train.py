"""train.py: the loss equations, truncated backprop, a short run, resume, and 2-process DDP."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import train as TR
from model import ModelConfig, WorldModel

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
K, F = TR.K, TR.F


class FakeModel(torch.nn.Module):
    """A 'predictor' with known errors: it predicts z_{j+1} = z_j + 1 + 0.1 * a_j[0]. With
    z_t = t and a_j[0] = j (the absolute time index), frame j's one-step error is 0.1 * j."""

    def __init__(self):
        super().__init__()
        self.cfg = ModelConfig(variant="jepa-wm")

    def predict(self, z, a):
        return z + 1 + 0.1 * a[..., 0][..., None, None, None]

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


def test_truncated_backprop():
    torch.manual_seed(0)
    cfg = ModelConfig(enc_dim=32, enc_depth=1, enc_heads=2, pred_dim=32, pred_depth=1, pred_heads=2,
                      adaln_init="small")
    m = WorldModel(cfg).double()
    h, w = cfg.latent_grid
    z = torch.randn(2, K + 1 + F, h, w, cfg.latent_dim, dtype=torch.float64, requires_grad=True)
    a = torch.randn(2, K + F, 3, dtype=torch.float64)
    _, _, parts = TR.rollout_loss(m, z, a, z.detach(), return_parts=True)
    for k in (3, F):                    # a later rollout term: L_k with k >= 2
        g, = torch.autograd.grad(parts["ar"][k - 2], z, retain_graph=True)
        # it flows through its own predictor call only, whose input window is detached: no
        # gradient reaches the context latents through the earlier calls
        assert g[:, :K + 1].abs().max().item() == 0.0
    g, = torch.autograd.grad(parts["L"][0], z, retain_graph=True)
    assert g[:, :K + 1].abs().max().item() > 0       # the teacher-forced term does reach them


def free_port():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_train(data, out, *extra, nproc=1):
    cmd = ([sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", "--master_addr=127.0.0.1",
            f"--master_port={free_port()}"] if nproc > 1 else [sys.executable]) + [
        os.path.join(ROOT, "train.py"), "--data", data, "--out", out, "--batch-size", "8",
        "--log-interval", "5", "--eval-interval", "5", "--warmup-steps", "2", *extra]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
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


def test_short_run_lowers_loss(tiny_data, tmp_path):
    out = str(tmp_path)
    run_train(tiny_data, out, "--max-steps", "30", "--name", "r", "--lr", "3e-3")
    h = history(out, "r")["history"]
    first, last = np.mean([x["pred"] for x in h[:5]]), np.mean([x["pred"] for x in h[-5:]])
    assert last < 0.7 * first, (first, last)
    assert os.path.exists(os.path.join(out, "r", "curves.png"))


def test_resume_equals_uninterrupted(tiny_data, tmp_path):
    out = str(tmp_path)
    args = ["--max-steps", "12", "--rollout", "--lr", "2e-3"]
    run_train(tiny_data, out, *args, "--name", "full")
    run_train(tiny_data, out, *args, "--name", "cut", "--stop-at-step", "7")
    run_train(tiny_data, out, *args, "--name", "cut", "--resume")
    a, b = history(out, "full"), history(out, "cut")
    assert [x["loss"] for x in a["history"]] == [x["loss"] for x in b["history"]]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k


def test_two_processes_match_one(tiny_data, tmp_path):
    out = str(tmp_path)
    args = ["--max-steps", "3", "--eval-interval", "3"]
    run_train(tiny_data, out, *args, "--name", "one")
    run_train(tiny_data, out, *args, "--name", "two", nproc=2)
    a, b = history(out, "one")["model"], history(out, "two")["model"]
    for k, v in a.items():
        assert torch.allclose(v, b[k], atol=2e-5, rtol=1e-4), k


def test_bad_flags(tiny_data, tmp_path):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--model", "nope", "--data", tiny_data],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode != 0 and "unknown --model" in r.stderr
    r = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--model", "jepa-wm", "--no-sigreg",
                        "--data", tiny_data], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode != 0 and "conflicts" in r.stderr
    r = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--model", "lewm", "--target-grad",
                        "--data", tiny_data], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode != 0 and "--target-grad conflicts" in r.stderr
    r = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--encoder", str(tmp_path / "none.pt"),
                        "--data", tiny_data, "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode != 0 and "cannot load an encoder" in r.stderr
    r = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--resume", "--data", tiny_data,
                        "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode != 0 and "no checkpoint" in r.stderr
