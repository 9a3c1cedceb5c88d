"""Shared fixtures: one tiny dataset per test session (built in a few seconds)."""
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import data as D  # noqa: E402
import forkrun  # noqa: E402


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    forkrun.start()          # the script runs' server imports torch while the tiny dataset builds
    root = str(tmp_path_factory.mktemp("data") / "tiny")
    D.build_dataset(root, D.DataConfig.tiny(), workers=2, verbose=False)
    return root


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_data, tmp_path_factory):
    """A world model trained for a few steps on the tiny dataset (via the real train.py)."""
    out = str(tmp_path_factory.mktemp("runs"))
    r = forkrun.run("train.py", "--data", tiny_data, "--out", out, "--name", "wm", "--max-steps", "4",
                    "--eval-interval", "4", "--batch-size", "8")
    assert r.returncode == 0, r.stderr[-3000:]
    return os.path.join(out, "wm", "ckpt.pt")


@pytest.fixture
def script_error():
    """refused(script, *argv): run `python script *argv` inside this process and return the
    error it exits with (a string: the one line `sys.exit(msg)` prints to stderr). The bad-input
    tests use it instead of a script run (forkrun.run), which would pay a process per case. A
    script that does not exit, or exits with 0, or dies of an uncaught exception (a traceback
    instead of a message) fails the test. The global state a script sets (argv, torch's
    RNG and thread count) is restored."""
    import runpy

    import torch
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def refused(script, *argv):
        saved = sys.argv, torch.get_rng_state(), torch.get_num_threads(), os.getcwd()
        sys.argv = [script, *map(str, argv)]
        try:
            os.chdir(root)
            runpy.run_path(os.path.join(root, script), run_name="__main__")
        except SystemExit as e:
            assert e.code not in (None, 0), f"{script} {argv} exited with {e.code!r}, expected an error"
            return str(e.code)
        finally:
            sys.argv = saved[0]
            torch.set_rng_state(saved[1]); torch.set_num_threads(saved[2]); os.chdir(saved[3])
        raise AssertionError(f"{script} {argv} ran to the end instead of refusing its input")
    return refused


@pytest.fixture
def parallel():
    """parallel(f, g, ...): call the functions of no arguments at the same time, one thread each,
    and return their results in order (the first exception is raised again here). For the tests'
    train.py and plan.py runs (forkrun.run), which each run on one thread: the suite is otherwise
    serial (its user time equals its wall time), so independent runs side by side use the second
    core. An in-process script (script_error) does not go in them: it changes sys.argv
    and the working directory, which every thread shares."""
    from concurrent.futures import ThreadPoolExecutor

    def run(*fns):
        with ThreadPoolExecutor(len(fns)) as pool:
            futures = [pool.submit(fn) for fn in fns]
            return [f.result() for f in futures]
    return run
