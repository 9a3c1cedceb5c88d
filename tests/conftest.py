"""Shared fixtures: one tiny dataset per test session (built in a few seconds)."""
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import data as D  # noqa: E402


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("data") / "tiny")
    D.build_dataset(root, D.DataConfig.tiny(), workers=2, verbose=False)
    return root


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_data, tmp_path_factory):
    """A world model trained for a few steps on the tiny dataset (via the real train.py)."""
    import subprocess
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = str(tmp_path_factory.mktemp("runs"))
    r = subprocess.run([sys.executable, os.path.join(root, "train.py"), "--data", tiny_data, "--out", out,
                        "--name", "wm", "--max-steps", "4", "--eval-interval", "4", "--batch-size", "8"],
                       capture_output=True, text=True, cwd=root, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    return os.path.join(out, "wm", "ckpt.pt")
