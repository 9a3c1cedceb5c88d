"""reproduce.sh's bookkeeping, with `python` replaced by a recorder (no training, ~1 s).

What is checked is the script's own logic, which a 2-4 h run would otherwise be the first to
exercise: every checkpoint a command reads is trained earlier in the script; a rerun skips what
finished and resumes what was interrupted; changed knobs (PLAN, the planner flags, included) are
refused; the plans use --plain-rollout unless PLAN says otherwise; and the transfer arms rerun
when SEEDS changes.
"""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(tmp_path, out, seeds=1, **env_extra):
    """Run reproduce.sh from a copy of the repo root whose `python` logs its argv and exits 0."""
    log = tmp_path / "calls.log"
    bindir = tmp_path / "bin"
    bindir.mkdir(exist_ok=True)
    fake = bindir / "python"
    # `python -c` (the script's JSON check) goes to the real interpreter; everything else is logged.
    fake.write_text(f'#!/bin/sh\nif [ "$1" = "-c" ]; then exec {sys.executable} "$@"; fi\n'
                    f'echo "$@" >> {log}\n')
    fake.chmod(0o755)
    env = dict(os.environ, PATH=f"{bindir}:{os.environ['PATH']}", SEEDS=str(seeds), OUT=str(out), **env_extra)
    if log.exists():
        log.unlink()
    r = subprocess.run(["bash", os.path.join(ROOT, "reproduce.sh")], env=env, capture_output=True, text=True,
                       cwd=tmp_path)
    calls = log.read_text().splitlines() if log.exists() else []
    return r, [c.split() for c in calls]


def flag(call, name):
    return call[call.index(name) + 1] if name in call else None


def test_fresh_run_order_and_dependencies(tmp_path):
    out = tmp_path / "repro"
    r, calls = run_script(tmp_path, out, seeds=2)
    assert r.returncode == 0, r.stderr
    scripts = [c[0] for c in calls]
    # 4 matched rows + 3 main rows x 2 seeds; 4 + 3 x 2 + 1 + 1 plans; 2 transfer arms; bench; report
    assert scripts.count("train.py") == 4 + 3 * 2
    assert scripts.count("plan.py") == 4 + 3 * 2 + 1 + 1          # the sweep: one pass over six sizes
    assert scripts.count("transfer.py") == 2 and scripts.count("bench.py") == 1
    assert scripts[0] == "data.py" and scripts[-1] == "report.py"
    trained = set()
    for c in calls:
        assert "--resume" not in c                       # nothing to resume in a fresh folder
        for f in ("--ckpt", "--init"):                   # what a command reads was trained before it
            if flag(c, f):
                assert os.path.dirname(flag(c, f)) in trained, (c, trained)
        if c[0] == "train.py":
            trained.add(os.path.join(flag(c, "--out"), flag(c, "--name")))
    # every seed's main rows exist, with that seed
    for s in range(2):
        names = {flag(c, "--name"): flag(c, "--seed") for c in calls if c[0] == "train.py"}
        for run in ("ad-e2e-jepa", "ad-e2e-jepa-rollout", "ad-e2e-jepa-nosigreg"):
            assert names[f"{run}-s{s}"] == str(s)
    assert all(flag(c, "--seeds") == "2" for c in calls if c[0] == "transfer.py")
    # the sweep is one pass over the six sizes, each written to the file report.py reads
    sweep = [c for c in calls if c[0] == "plan.py" and "," in flag(c, "--vocab")]
    assert len(sweep) == 1 and flag(sweep[0], "--vocab") == "256,512,1024,2048,4096,8192"
    assert flag(sweep[0], "--json") == str(out / "ad-e2e-jepa-rollout-sweep-s0" / "plan_vocab{vocab}_test.json")
    # the README's Results were planned with the plain rollout in calls of 256 candidates: every
    # plan regenerates them so
    assert all("--plain-rollout" in c and flag(c, "--batch") == "256" for c in calls if c[0] == "plan.py")


def test_rerun_skips_finished_and_resumes_interrupted(tmp_path):
    out = tmp_path / "repro"
    run_script(tmp_path, out)
    # lewm finished (train.json + its plan); ad-e2e-jepa-s0 was interrupted (checkpoint, no train.json);
    # the pretrained transfer arm finished with 1 seed.
    (out / "lewm-300-s0").mkdir(parents=True)
    (out / "lewm-300-s0" / "train.json").write_text("{}")
    (out / "lewm-300-s0" / "plan_vocab256_test.json").write_text("{}")
    (out / "ad-e2e-jepa-s0").mkdir()
    (out / "ad-e2e-jepa-s0" / "ckpt.pt").write_bytes(b"")
    (out / "transfer_pretrained").mkdir()
    (out / "transfer_pretrained" / "transfer.json").write_text(json.dumps({"seeds": [0]}))
    r, calls = run_script(tmp_path, out)
    assert r.returncode == 0, r.stderr
    names = [flag(c, "--name") for c in calls if c[0] == "train.py"]
    assert "lewm-300-s0" not in names and len(names) == 4 + 3 - 1
    resumed = [flag(c, "--name") for c in calls if "--resume" in c]
    assert resumed == ["ad-e2e-jepa-s0"]
    plans = [flag(c, "--ckpt") for c in calls if c[0] == "plan.py"]
    assert str(out / "lewm-300-s0" / "ckpt.pt") not in plans and len(plans) == 4 + 3 + 1 + 1 - 1
    arms = [flag(c, "--projector") for c in calls if c[0] == "transfer.py"]
    assert arms == ["random"]
    # SEEDS=2 later: the 1-seed transfer result is stale and reruns; the seed-0 runs stay skipped
    r, calls = run_script(tmp_path, out, seeds=2)
    assert r.returncode == 0, r.stderr
    assert [flag(c, "--projector") for c in calls if c[0] == "transfer.py"] == ["pretrained", "random"]
    assert "lewm-300-s0" not in [flag(c, "--name") for c in calls if c[0] == "train.py"]


def test_changed_knobs_are_refused(tmp_path):
    out = tmp_path / "repro"
    assert run_script(tmp_path, out)[0].returncode == 0
    r, calls = run_script(tmp_path, out, PLAN_DENSE="10")
    assert r.returncode != 0 and "PLAN_DENSE=20" in r.stderr and "another OUT" in r.stderr
    assert calls == []                                   # refused before running anything
    # PLAN="" (plan.py's default planner) is another experiment too; in a new folder it plans without the flag
    r, calls = run_script(tmp_path, out, PLAN="")
    assert r.returncode != 0 and "PLAN=" in r.stderr and calls == []
    r, calls = run_script(tmp_path, tmp_path / "repro-cached", PLAN="")
    assert r.returncode == 0 and not any("--plain-rollout" in c for c in calls)


def test_recipe_knobs_default_to_the_defaults_and_are_refused_when_changed(tmp_path):
    # By default the script runs today's recipe: data.py's number of training maps and train.py's
    # single-step steps, read here from the code itself (so that a new default cannot leave the
    # script on an old recipe, as happened in the fifteenth session), on train.py's default data
    # folder. TRAIN_MAPS / STEPS run it on another recipe, in its own data folder.
    import train
    from data import DataConfig
    maps, steps = DataConfig().train_maps, train.DEFAULT_STEPS
    assert (maps, steps) == (72, 3000)                   # the values the README's Results name
    out = tmp_path / "repro"
    r, calls = run_script(tmp_path, out)
    assert r.returncode == 0, r.stderr
    assert calls[0][:5] == ["data.py", "--out", "data/toy", "--train-maps", str(maps)]
    assert all(flag(c, "--data") == "data/toy" for c in calls if c[0] == "train.py")
    assert flag(next(c for c in calls if flag(c, "--name") == "ad-e2e-jepa-s0"), "--max-steps") == str(steps)
    r, calls = run_script(tmp_path, out, TRAIN_MAPS="24", STEPS="4500")
    assert r.returncode != 0 and "TRAIN_MAPS=24 STEPS=4500" in r.stderr and calls == []
    r, calls = run_script(tmp_path, tmp_path / "repro24", TRAIN_MAPS="24", STEPS="4500")
    assert r.returncode == 0, r.stderr
    assert calls[0][:5] == ["data.py", "--out", "data/toy-24", "--train-maps", "24"]
    assert all(flag(c, "--data") == "data/toy-24" for c in calls if c[0] == "train.py")
    assert flag(next(c for c in calls if flag(c, "--name") == "ad-e2e-jepa-s0"), "--max-steps") == "4500"


def test_batch_and_rank_knobs_change_the_main_rows_only(tmp_path):
    # BATCH / RANK (the stacked recipe of the README's Training section): the single-step rows
    # train at BATCH, the rollout rows add the RANK flags to their phase; the matched rows and the
    # SIGReg ablation are untouched. By default the single-step rows train at 64, the rollout rows
    # have train.py --rollout's own ranking term, and a folder made with the defaults refuses the knobs.
    out = tmp_path / "repro"
    r, calls = run_script(tmp_path, out)
    assert r.returncode == 0, r.stderr
    train_calls = {flag(c, "--name"): c for c in calls if c[0] == "train.py"}
    assert flag(train_calls["ad-e2e-jepa-s0"], "--batch-size") == "64"
    import train
    assert train.DEFAULT_BATCH == 64                     # the script's default is train.py's own
    # the rollout rows' RANK flags by default resolve to train.py --rollout's own settings
    rollout = train_calls["ad-e2e-jepa-rollout-s0"]
    given = rollout[rollout.index("--seed") + 2:rollout.index("--data")]
    keys = ("rank_weight", "rank_final", "rank_horizon", "rank_every", "rank_negatives", "rank_hard", "rank_hard_yaw", "rank_temp")
    resolved = lambda argv: {k: getattr(train.parse_args(argv), k) for k in keys}
    assert given and resolved(["--rollout"] + given) == resolved(["--rollout"])
    assert (out / "knobs").read_text().endswith(f"RANK={' '.join(given)}\n")
    assert not any("--rank-weight" in c for n, c in train_calls.items() if n != "ad-e2e-jepa-rollout-s0")
    r, calls = run_script(tmp_path, out, BATCH="32")
    assert r.returncode != 0 and "BATCH=32" in r.stderr and calls == []
    # a RANK that turns the term on must name its horizons (the meaning of a bare --rank-weight
    # changed in the twenty-sixth session)
    r, calls = run_script(tmp_path, tmp_path / "bare", RANK="--rank-weight 0.6")
    assert r.returncode != 0 and "add --rank-final" in r.stderr and calls == []
    rank = "--rank-weight 0.6 --rank-every 2 --no-rank-final"
    r, calls = run_script(tmp_path, tmp_path / "stack", BATCH="32", STEPS="6000", WARM="6000x32", RBATCH="32", RANK=rank)
    assert r.returncode == 0, r.stderr
    train_calls = {flag(c, "--name"): c for c in calls if c[0] == "train.py"}
    single, rollout = train_calls["ad-e2e-jepa-s0"], train_calls["ad-e2e-jepa-rollout-s0"]
    assert (flag(single, "--batch-size"), flag(single, "--max-steps")) == ("32", "6000")
    assert f"--seed 0 {rank} " in " ".join(rollout) and flag(rollout, "--init").endswith("ad-e2e-jepa-s0/ckpt.pt")
    others = [c for n, c in train_calls.items() if n not in ("ad-e2e-jepa-s0", "ad-e2e-jepa-rollout-s0")]
    assert flag(rollout, "--batch-size") == "32"
    assert len(others) == 5 and not any("--rank-weight" in c or flag(c, "--batch-size") == "32" for c in others)
    assert (tmp_path / "stack" / "knobs").read_text().endswith(f"STEPS=6000 BATCH=32 RANK={rank}\n")


def test_warm_knob_defaults_to_train_py_rollout_warm_start(tmp_path):
    # WARM (the rollout rows' warm start) and RBATCH (their rollout phase's batch) default to
    # train.py --rollout's own, read from the code: the rollout rows then train their warm start
    # themselves (no --init), and the folder records both. A WARM equal
    # to the single-step rows' STEPSxBATCH starts the rollout rows from those rows' checkpoints and
    # is not recorded, which is how every folder made before the knob existed ran (the next tests).
    import train
    out = tmp_path / "repro"
    r, calls = run_script(tmp_path, out, seeds=2)
    assert r.returncode == 0, r.stderr
    for seed in (0, 1):
        rollout = next(c for c in calls if flag(c, "--name") == f"ad-e2e-jepa-rollout-s{seed}")
        assert "--init" not in rollout and flag(rollout, "--seed") == str(seed)
        a = train.parse_args(rollout[1:])
        assert (a.warm_steps, a.warm_batch_size) == (train.DEFAULT_WARM_STEPS, train.DEFAULT_WARM_BATCH)
        assert a.max_steps is None and a.lr is None                 # --rollout's own 500 steps at 3e-4
        assert a.batch_size == train.DEFAULT_ROLLOUT_BATCH           # RBATCH: --rollout's own batch
    assert (train.DEFAULT_WARM_STEPS, train.DEFAULT_WARM_BATCH) == (12000, 16)     # the README's default
    knobs = (out / "knobs").read_text()
    assert f" WARM={train.DEFAULT_WARM_STEPS}x{train.DEFAULT_WARM_BATCH} RBATCH={train.DEFAULT_ROLLOUT_BATCH} " in knobs
    r, calls = run_script(tmp_path, out, WARM="3000x64")          # another warm start: another folder
    assert r.returncode != 0 and "WARM=12000x16" in r.stderr and calls == []
    r, calls = run_script(tmp_path, out, RBATCH="32")             # another rollout batch: another folder
    assert r.returncode != 0 and "RBATCH=16" in r.stderr and calls == []
    # the README's Results: the --init chain at the rollout batch of every folder made before RBATCH
    # (32), neither recorded
    r, calls = run_script(tmp_path, tmp_path / "chain", WARM="3000x64", RBATCH="32")
    assert r.returncode == 0, r.stderr
    rollout = next(c for c in calls if flag(c, "--name") == "ad-e2e-jepa-rollout-s0")
    assert flag(rollout, "--init").endswith("ad-e2e-jepa-s0/ckpt.pt") and "--warm-steps" not in rollout
    assert flag(rollout, "--batch-size") == "32"
    assert "WARM=" not in (tmp_path / "chain" / "knobs").read_text()
    assert "RBATCH=" not in (tmp_path / "chain" / "knobs").read_text()
    for bad in ("8000", "8000x", "x16", "8000x16x2", "0x16"):
        r, calls = run_script(tmp_path, tmp_path / "bad", WARM=bad)
        assert r.returncode != 0 and "must be STEPSxBATCH" in r.stderr and calls == [], bad
    for bad in ("0", "16x", "-1", "a"):
        r, calls = run_script(tmp_path, tmp_path / "bad", RBATCH=bad)
        assert r.returncode != 0 and "RBATCH" in r.stderr and "positive integer" in r.stderr and calls == [], bad


def test_a_folder_from_before_the_recipe_knobs_is_the_24_map_recipe(tmp_path):
    # Folders made when TRAIN_MAPS / STEPS were not recorded (out/repro, the 24-map Results) hold
    # the 24-map, 4500-step recipe (and the paper's rollout loss alone, as every folder from before
    # RANK was recorded: the next test): they resume with those knobs and refuse today's defaults.
    out = tmp_path / "repro"
    out.mkdir()
    (out / "knobs").write_text("BASE_STEPS=300 PLAN_DENSE=20 SWEEP_SCENES=25\n")
    r, calls = run_script(tmp_path, out)
    assert r.returncode != 0 and "TRAIN_MAPS=24 STEPS=4500 RANK=--rank-weight 0," in r.stderr and calls == []
    r, calls = run_script(tmp_path, out, TRAIN_MAPS="24", STEPS="4500", WARM="4500x64", RBATCH="32", RANK="--rank-weight 0")
    assert r.returncode == 0, r.stderr
    assert calls[0][:3] == ["data.py", "--out", "data/toy-24"]


def test_a_folder_from_before_rank_was_recorded_is_the_papers_rollout_loss(tmp_path):
    # Folders made when RANK was recorded only if set (out/repro: the Results until the
    # twenty-sixth session) trained their rollout rows with the paper's loss alone: they resume
    # with RANK="--rank-weight 0" and refuse today's default; a RANK recorded then without
    # --rank-final (out/repro-stack) ranked at every horizon: it resumes with --no-rank-final.
    old = "BASE_STEPS=300 PLAN_DENSE=20 SWEEP_SCENES=25 TRAIN_MAPS=72 STEPS=3000"
    out = tmp_path / "repro"
    out.mkdir()
    (out / "knobs").write_text(old + "\n")
    r, calls = run_script(tmp_path, out)
    assert r.returncode != 0 and "RANK=--rank-weight 0," in r.stderr and calls == []
    r, calls = run_script(tmp_path, out, WARM="3000x64", RBATCH="32", RANK="--rank-weight 0")
    assert r.returncode == 0, r.stderr
    rollout = next(c for c in calls if flag(c, "--name") == "ad-e2e-jepa-rollout-s0")
    assert flag(rollout, "--rank-weight") == "0"
    stack = tmp_path / "stack"
    stack.mkdir()
    (stack / "knobs").write_text(old.replace("3000", "6000") + " BATCH=32 RANK=--rank-weight 0.6 --rank-every 2\n")
    r, calls = run_script(tmp_path, stack, BATCH="32", STEPS="6000", WARM="6000x32", RBATCH="32",
                          RANK="--rank-weight 0.6 --rank-every 2 --rank-final")
    assert r.returncode != 0 and "--no-rank-final, this run" in r.stderr and calls == []
    r, calls = run_script(tmp_path, stack, BATCH="32", STEPS="6000", WARM="6000x32", RBATCH="32",
                          RANK="--rank-weight 0.6 --rank-every 2 --no-rank-final")
    assert r.returncode == 0, r.stderr
