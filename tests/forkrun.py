"""Run a script (`python train.py ...`) in a process forked from a server that has already imported
torch: the tests' ~20 script runs then skip the ~6 s of imports each one would pay as a fresh
interpreter (torch 2.6 s; torch._dynamo 2.4 s, which torch.optim imports on the first AdamW; then
this project's modules), on a tiny run of ~3 s of real work.

How: multiprocessing's "forkserver" start method. Its server is a fresh interpreter (not a fork
of pytest, whose OpenMP threads a fork could not carry) that imports PRELOAD once and then forks
one child per run. The child is what `python script argv` would be: its own process, the
script run as __main__ from its file, its stdout and stderr (file descriptors 1 and 2) captured,
the exit status that `sys.exit(msg)` gives (1, the message on stderr). Two differences, neither
visible to a run: the modules come already imported, and the process is a fork, not an exec.

Threads: the server starts with OMP_NUM_THREADS=1, so every run's torch, numpy and OpenMP use one
thread, as the tests' subprocesses did (two runs side by side then share the two cores).

tests/test_train.py's test_short_run_lowers_loss checks a forked run against the same run in a
fresh interpreter: every loss and weight equal. Where there is no forkserver (Windows), run() is
a plain subprocess.
"""
import multiprocessing
import os
import runpy
import subprocess
import sys
import tempfile
import threading

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PRELOAD = ["torch", "torch._dynamo", "numpy", "PIL.Image",
           "data", "model", "sigreg", "metrics", "train", "plan", "pretrain", "transfer"]
_ctx, _lock = None, threading.Lock()


def start():
    """Start the server (it imports PRELOAD in the background; the first run waits for it)."""
    global _ctx
    with _lock:
        if _ctx is None and "forkserver" in multiprocessing.get_all_start_methods():
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(PRELOAD)
            # the server is spawned with this process's environment: one thread for its libraries
            saved = os.environ.get("OMP_NUM_THREADS")
            os.environ["OMP_NUM_THREADS"] = "1"
            try:
                from multiprocessing import forkserver
                forkserver.ensure_running()
            finally:
                if saved is None:
                    del os.environ["OMP_NUM_THREADS"]
                else:
                    os.environ["OMP_NUM_THREADS"] = saved
            _ctx = ctx
    return _ctx


def _child(script, argv, env, out, err):
    """In the forked child: become `python script argv` started in ROOT with the environment env."""
    for fd, path in ((1, out), (2, err)):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(f, fd)
        os.close(f)
    os.environ.clear()
    os.environ.update(env)
    os.chdir(ROOT)
    sys.argv = [script, *argv]
    sys.path.insert(0, ROOT)                 # as `python script` puts the script's folder first
    import torch
    torch.set_num_threads(1)
    try:
        runpy.run_path(os.path.join(ROOT, script), run_name="__main__")
    finally:                                 # SystemExit goes on to multiprocessing, which exits with its code
        sys.stdout.flush()
        sys.stderr.flush()


def run(script, *argv, timeout=300):
    """`python script *argv` in ROOT: a subprocess.CompletedProcess with returncode, stdout, stderr."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if "forkserver" not in multiprocessing.get_all_start_methods():   # Windows: a plain subprocess
        return subprocess.run([sys.executable, script, *map(str, argv)], capture_output=True, text=True, cwd=ROOT,
                              env=env, timeout=timeout)
    with tempfile.TemporaryDirectory() as d:
        out, err = os.path.join(d, "stdout"), os.path.join(d, "stderr")
        p = start().Process(target=_child, args=(script, [str(a) for a in argv], env, out, err))
        p.start()
        p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join()
            raise subprocess.TimeoutExpired([script, *argv], timeout)
        with open(out) as fo, open(err) as fe:
            return subprocess.CompletedProcess([script, *argv], p.exitcode, fo.read(), fe.read())
