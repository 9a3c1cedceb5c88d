"""pretrain.py: the crop geometry, the LeJEPA loss, and an encoder that train.py really uses."""
import os

import torch

import forkrun
import pretrain as PT
from sigreg import SIGReg


def test_crop_views_geometry():
    H, W = 8, 16
    ramp = torch.arange(W).float().view(1, 1, 1, W).expand(1, 3, H, W).contiguous()   # pixel value = column
    one, zero = torch.ones(1), torch.zeros(1)
    assert torch.allclose(PT.crop_views(ramp, one, one, zero, zero), ramp, atol=1e-5)           # identity
    assert torch.allclose(PT.crop_views(ramp, -one, one, zero, zero), ramp.flip(-1), atol=1e-5)  # flip
    # the right half, zoomed 2x: output column c reads input column W/2 + (c + 0.5)/2 - 0.5
    half = PT.crop_views(ramp, 0.5 * one, one, 0.5 * one, zero)
    expect = (W / 2 + (torch.arange(W) + 0.5) / 2 - 0.5).clamp(max=W - 1)      # border padding at the edge
    assert torch.allclose(half[0, 0, 0], expect, atol=1e-4)


def test_lejepa_loss_terms():
    sigreg = SIGReg(num_directions=64)
    g = torch.Generator().manual_seed(0)
    e = torch.randn(1, 256, 8).expand(3, 256, 8)                   # 3 identical views
    loss, pred, reg = PT.lejepa_loss(e, sigreg, 0.05, g)
    assert pred.item() < 1e-12 and torch.isclose(loss, 0.05 * reg)
    e2 = torch.stack([e[0], -e[0]])                                # two views, mean 0: pred = mean(e^2)
    _, pred2, _ = PT.lejepa_loss(e2, sigreg, 0.05, g)
    assert torch.isclose(pred2, e[0].pow(2).mean())


def test_pretrained_encoder_is_the_one_train_uses(tiny_data, tmp_path):
    enc_dir = str(tmp_path / "enc")
    r = forkrun.run("pretrain.py", "--data", tiny_data, "--out", enc_dir, "--steps", "3", "--batch-size", "8",
                    "--log-interval", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    losses = [float(l.split("loss ")[1].split()[0]) for l in r.stdout.splitlines() if l.startswith("step")]
    assert len(losses) == 3
    r = forkrun.run("train.py", "--data", tiny_data, "--out", str(tmp_path), "--name", "wm", "--max-steps", "2",
                    "--eval-interval", "2", "--batch-size", "8", "--encoder", os.path.join(enc_dir, "encoder.pt"))
    assert r.returncode == 0, r.stderr[-2000:]
    enc = torch.load(os.path.join(enc_dir, "encoder.pt"), weights_only=False)["encoder"]
    sd = torch.load(os.path.join(tmp_path, "wm", "ckpt.pt"), weights_only=False)["model"]
    from model import ModelConfig, WorldModel
    rand = WorldModel(ModelConfig()).encoder.state_dict()
    for k, v in enc.items():
        assert torch.equal(sd["encoder." + k], v)                  # the frozen encoder is the pretrained one
    assert any(not torch.equal(rand[k], v) for k, v in enc.items())   # and pretraining changed it
