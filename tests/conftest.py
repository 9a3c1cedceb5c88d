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
