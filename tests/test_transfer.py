"""Tests of transfer.py: the policy's shapes and its embeddings, that training lowers the loss and is
deterministic, the pretrained/random projector initializations, the rejection of checkpoints without a
patch projector, and one tiny end-to-end run of the script. Run: python -m pytest -q tests/test_transfer.py"""
import dataclasses
import json
import os
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import data as D  # noqa: E402
import forkrun  # noqa: E402
import train as T_  # noqa: E402
import transfer as TR  # noqa: E402
from model import SIZES, ModelConfig, WorldModel  # noqa: E402

torch.set_num_threads(1)   # the tests share the machine with training runs


def save_ckpt(path, data_dir, variant="ad-e2e-jepa", seed=0):
    """A checkpoint in train.py's format around a tiny, untrained world model; its projector is
    perturbed so that 'pretrained' weights differ from any fresh default init."""
    torch.manual_seed(seed)
    cfg = ModelConfig(variant=variant, **SIZES["tiny"])
    model = WorldModel(cfg)
    with torch.no_grad():
        for p in model.projector.parameters():
            p.add_(0.1 * torch.randn_like(p))
    meta = D.Dataset(data_dir, "val", load_frames=False).meta
    torch.save({"model": model.state_dict(), "model_config": dataclasses.asdict(cfg), "config": {"rollout": False},
                "data": data_dir, "data_hash": meta["settings_hash"], "step": 0}, path)
    return path


@pytest.fixture(scope="module")
def setup(tiny_data, tmp_path_factory):
    path = save_ckpt(str(tmp_path_factory.mktemp("ckpt") / "ckpt.pt"), tiny_data)
    wm, ckpt = TR.load_world_model(path)
    ds = D.Dataset(tiny_data, "train")
    feats = T_.encode_frames(wm, ds.frames, "cpu")            # (n, 8, 16, 32), no cache
    return dict(path=path, wm=wm, ckpt=ckpt, ds=ds, feats=feats, pose_std=TR.pose_scale(ds))


def make_policy(wm, kind="pretrained", seed=0):
    proj = TR.make_projector(wm, kind, seed)
    torch.manual_seed(seed)
    return TR.ImitationPolicy(proj, wm.cfg.frames, wm.cfg.latent_grid, wm.cfg.latent_dim, width=32, heads=4)


def test_policy_shapes_and_embeddings(setup):
    wm = setup["wm"]
    pol = make_policy(wm)
    mean = torch.randn(8, 3)
    pol.set_mean_trajectory(mean)
    s = torch.randn(3, 4, 8, 16, 32)                          # (B, K+1, Hp, Wp, D) tiny encoder features
    cmd = torch.tensor([0, 1, 2])
    out = pol(s, cmd)
    assert out.shape == (3, 8, 3)
    # zero-init output layer: step 0 predicts exactly the mean trajectory, whatever the input
    assert torch.allclose(out, mean.expand(3, 8, 3))
    torch.nn.init.normal_(pol.mlp[-1].weight)
    out = pol(s, cmd)
    # the command must reach the output ...
    assert not torch.allclose(out[0], pol(s[:1], torch.tensor([2]))[0])
    # ... and so must the frame order, through the temporal embedding alone: attention is permutation
    # invariant over tokens, so with time_embed zeroed, reversing the frames changes nothing
    rev = s.flip(1)
    assert not torch.allclose(pol(rev, cmd), out, atol=1e-5)
    with torch.no_grad():
        pol.time_embed.zero_()
    assert torch.allclose(pol(rev, cmd), pol(s, cmd), atol=1e-5)


def test_projector_initialization(setup):
    wm, sd = setup["wm"], setup["ckpt"]["model"]
    pre, rnd, rnd2 = make_policy(wm, "pretrained"), make_policy(wm, "random"), make_policy(wm, "random")
    ck = {k[len("projector."):]: v for k, v in sd.items() if k.startswith("projector.")}
    assert ck and ck.keys() == pre.projector.state_dict().keys()
    for k, v in pre.projector.state_dict().items():
        assert torch.equal(v, ck[k]), k                       # an exact copy of the checkpoint's projector
        assert not torch.allclose(rnd.projector.state_dict()[k], ck[k]), k
        assert torch.equal(rnd.projector.state_dict()[k], rnd2.projector.state_dict()[k])   # seeded
    assert pre.projector.state_dict()[k].data_ptr() != wm.projector.state_dict()[k].data_ptr()  # a copy
    # paired comparison: for one seed the head starts identical, only the projector differs
    head = lambda p: {k: v for k, v in p.state_dict().items() if not k.startswith("projector.")}
    assert all(torch.equal(v, head(rnd)[k]) for k, v in head(pre).items())
    assert all(p.requires_grad for p in rnd.projector.parameters())


def run_fit(setup, steps, seed=0):
    pol = make_policy(setup["wm"], "random", seed)
    ds, feats, std = setup["ds"], setup["feats"], setup["pose_std"]
    pol.set_mean_trajectory((ds.poses[:, D.K + 1:] / std).mean(0))
    cfg = dict(seed=seed, max_steps=steps, batch_size=16, lr=3e-3, warmup_steps=2, weight_decay=0.05,
               grad_clip=1.0, log_interval=10 ** 6, eval_interval=10 ** 6)
    before = TR.predict(pol, ds, feats, std, "cpu")[1]
    TR.fit(pol, ds, feats, std, cfg, "cpu", log=lambda *a: None)
    return pol, before, TR.predict(pol, ds, feats, std, "cpu")[1]


def test_training_lowers_loss_and_is_deterministic(setup):
    pol, before, after = run_fit(setup, 40)
    # over the whole (tiny) train split, starting from the mean-trajectory predictor
    assert after < 0.7 * before, (before, after)
    p1, _, _ = run_fit(setup, 5)
    p2, _, _ = run_fit(setup, 5)
    assert all(torch.equal(v, p2.state_dict()[k]) for k, v in p1.state_dict().items())


def test_rejects_bad_checkpoints(tiny_data, tmp_path):
    lewm = save_ckpt(str(tmp_path / "lewm.pt"), tiny_data, variant="lewm")
    with pytest.raises(SystemExit, match="no patch projector.*Only ad-e2e-jepa"):
        TR.load_world_model(lewm)
    with pytest.raises(SystemExit, match="does not exist"):
        TR.load_world_model(str(tmp_path / "missing.pt"))
    bad = save_ckpt(str(tmp_path / "bad.pt"), tiny_data)
    ck = torch.load(bad, weights_only=False)
    ck["model"]["projector.0.weight"] = ck["model"]["projector.0.weight"][:, :, :1]   # a 2x1 kernel
    torch.save(ck, bad)
    with pytest.raises(SystemExit, match="projector.0.weight"):
        TR.load_world_model(bad)


def test_script_end_to_end(setup, tmp_path):
    r = forkrun.run("transfer.py", "--projector", "random", "--ckpt", setup["path"], "--steps", "6", "--batch-size", "8",
                    "--seeds", "2", "--out", str(tmp_path), timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "EPDMS" in r.stdout and "command-mean trajectory" in r.stdout
    res = json.load(open(tmp_path / "transfer.json"))
    for k in ("epdms", "epdms_dagger", "nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "fde", "dx", "dy",
              "dtheta_deg", "goal_dist", "scenes"):
        assert k in res, k
    assert [r["seed"] for r in res["per_seed"]] == [0, 1] and "epdms" in res["std"]
    assert np.isclose(res["epdms"], np.mean([r["epdms"] for r in res["per_seed"]]))
    assert (tmp_path / "policy_seed1.pt").exists()
