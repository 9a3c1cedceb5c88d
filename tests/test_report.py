"""report.py: the results file is the runs' numbers, aggregated over seeds, with nothing made up."""
import json
import os

import numpy as np

import report as R

PLAN_KEYS = ("epdms", "epdms_dagger", "time_s", "fde", "dx", "dy", "dtheta_deg", "hit1", "hit5") + R.SUB


def fake_plan(value, vocab=256, scenes=660):
    """A plan JSON in plan.py's layout whose every metric equals value."""
    row = {k: float(value) for k in PLAN_KEYS}
    base = {name: dict(row, hit1=None, hit5=None, time_s=None) for name in ("pose oracle", "constant velocity", "random candidate")}
    base["pose oracle"]["fde"] = value / 10
    return dict(row, cost_rank_corr=0.5, scenes=scenes, goal_dist=24.0, vocab=vocab, baselines=base)


def write(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(obj, fh)


def test_main_rows_are_mean_and_std_over_seeds_and_sweep_is_ordered_by_n(tmp_path):
    out = str(tmp_path)
    for seed, v in ((0, 50.0), (1, 60.0), (2, 61.0)):
        write(f"{out}/ad-e2e-jepa-s{seed}/plan_vocab256_test.json", fake_plan(v))
    write(f"{out}/ad-e2e-jepa-rollout-s0/plan_vocab256_test.json", fake_plan(70.0))
    write(f"{out}/ad-e2e-jepa-rollout-s0/train.json", {"final": {"step": 321, "val_loss": 0.5, "eff_rank": 30.0, "dim": 32},
                                                             "config": {"max_steps": 321, "rank_weight": 0.3,
                                                                        "rank_final": True, "batch_size": 32}})
    for n in (2048, 256, 1024):                       # glob order is not numeric order
        write(f"{out}/ad-e2e-jepa-rollout-sweep-s0/plan_vocab{n}_test.json", fake_plan(n / 100, vocab=n, scenes=25))
    write(f"{out}/ad-e2e-jepa-sweep-s0/plan_vocab512_test.json", fake_plan(7.0, vocab=512, scenes=25))
    res, md = R.report(out)
    m, sd, n = res["table1"]["ad-e2e-jepa"]["epdms"]
    assert n == 3 and np.isclose(m, np.mean([50, 60, 61])) and np.isclose(sd, np.std([50, 60, 61]))
    assert f"{np.mean([50, 60, 61]):.1f} ± {np.std([50, 60, 61]):.1f}" in md
    assert res["table1"]["ad-e2e-jepa-rollout"]["epdms"] == [70.0, 0.0, 1]
    # the labels name the steps each row's own train.json records; a row without one says so
    assert "| + rollout (`train.py --rollout --batch-size 32`: + 321 rollout steps of batch 32) | 1 | 70.0 |" in md
    assert "| AD-E2E-JEPA (`train.py`: ? single-step steps) | 3 |" in md
    assert any(p.endswith("ad-e2e-jepa-s0/train.json") for p in res["missing"])
    assert list(res["sweep"]) == [256, 1024, 2048]
    # the single-step model's sweep of older passes is its own table, not mixed into the rollout model's
    assert list(res["sweep_single_step"]) == [512]
    assert "## More candidates, the `--rollout` model (seed 0, 25 test scenes)" in md
    assert "## More candidates, the single-step model (seed 0, 25 test scenes)" in md
    # runs that reproduce.sh makes but this folder lacks are listed, not skipped silently
    assert any(p.endswith("bench.json") for p in res["missing"]) and "## Missing" in md
    assert not any("sweep" in p for p in res["missing"])
    os.makedirs(tmp_path / "empty")
    res, md = R.report(str(tmp_path / "empty"))                    # a folder with no sweep at all
    assert any(p.endswith("ad-e2e-jepa-rollout-sweep-s0/plan_vocab256_test.json") for p in res["missing"])


def test_the_sweep_gives_standard_errors_and_paired_differences_from_the_scenes(tmp_path):
    # two sizes of a one-pass sweep (plan.py --vocab 256,512) on the same three scenes, by hand:
    # EPDMS 50, 60, 70 and 55, 60, 80; the SE of the first is std([50, 60, 70], ddof 1) / sqrt(3) =
    # 10 / 1.732 = 5.77, the paired difference 5, 0, 10: mean +5, SE 5 / 1.732 = 2.89
    out = str(tmp_path)
    one_pass = dict(sizes=[256, 512], candidates=767, time_s=1.5)
    for n, ep, fde in ((256, [50.0, 60.0, 70.0], [4.0, 5.0, 6.0]), (512, [55.0, 60.0, 80.0], [4.0, 4.0, 4.0])):
        p = dict(fake_plan(np.mean(ep), vocab=n, scenes=3), time_s=None, sweep=one_pass,
                 fde=np.mean(fde), per_scene=dict(scene=[0, 5, 9], epdms=ep, fde=fde))
        write(f"{out}/ad-e2e-jepa-rollout-sweep-s0/plan_vocab{n}_test.json", p)
    res, md = R.report(out)
    row256, row512 = (next(line for line in md.splitlines() if line.startswith(f"| {n} |")) for n in (256, 512))
    assert "| 60.0 ± 5.8 |" in row256 and "| 5.00 ± 0.58 |" in row256 and "| – | – |" in row256
    assert "| 65.0 ± 7.6 |" in row512 and "| +5.0 ± 2.9 | -1.00 ± 0.58 |" in row512
    assert "`plan.py --vocab 256,512`: 767 candidates per scene" in md
    assert row512.count("| – |") == 1                                # its own time: not measured in one pass


def test_cli_refuses_a_folder_that_does_not_exist(tmp_path, script_error):
    assert "run `bash reproduce.sh` first" in script_error("report.py", tmp_path / "nope")


def test_the_rollout_rows_label_is_the_command_of_its_ranking_term():
    # relative to train.py --rollout's defaults, which report.py (numpy only) keeps a copy of
    import train
    a = train.parse_args(["--rollout"])
    assert {k: getattr(a, k) for k in R.RANK_DEFAULTS} == R.RANK_DEFAULTS
    assert R.rank_flags(R.RANK_DEFAULTS) == ""
    assert R.rank_flags({}) == R.rank_flags({"rank_weight": 0.0}) == " --rank-weight 0"   # before the term existed
    # a config from before --rank-final existed ranked at every horizon
    assert R.rank_flags({"rank_weight": 0.6, "rank_every": 2}) == " --rank-weight 0.6 --no-rank-final --rank-every 2"
    assert R.rank_flags(dict(R.RANK_DEFAULTS, rank_final=False, rank_horizon=4)) == " --rank-horizon 4"
    # each flag string is what train.py resolves back to the same settings
    for cfg in ({"rank_weight": 0.6, "rank_every": 2}, dict(R.RANK_DEFAULTS, rank_final=False, rank_horizon=4),
                dict(R.RANK_DEFAULTS, rank_hard=2, rank_temp=0.05), dict(R.RANK_DEFAULTS, rank_hard=3, rank_hard_yaw=0.0), {}):
        a = train.parse_args(["--rollout"] + R.rank_flags(cfg).split())
        assert all(getattr(a, k) == cfg.get(k, v) for k, v in R.RANK_MISSING.items()), cfg


def test_the_rollout_rows_label_names_its_own_warm_start():
    # a run that trained its warm start says so, with flags where it is not train.py --rollout's
    # default (which report.py keeps a copy of); one started from another run (--init) has none
    import train
    assert R.WARM_DEFAULT == (train.DEFAULT_WARM_STEPS, train.DEFAULT_WARM_BATCH)
    assert R.ROLLOUT_BATCH_DEFAULT == train.DEFAULT_ROLLOUT_BATCH
    assert R.batch_flag({"batch_size": train.DEFAULT_ROLLOUT_BATCH}) == ""
    assert train.parse_args(["--rollout"] + R.batch_flag({"batch_size": 32}).split()).batch_size == 32
    assert R.warm_of({"warm_steps": 0, "init": "x/ckpt.pt", "warm_batch_size": 64}) == ("", "")
    assert R.warm_of({}) == ("", "")                            # a config from before the warm start existed
    flags, words = R.warm_of({"warm_steps": 12000, "warm_batch_size": 16})
    assert flags == "" and words.startswith("a 12000 × 16 ")
    flags, words = R.warm_of({"warm_steps": 3000, "warm_batch_size": 64})
    a = train.parse_args(["--rollout"] + flags.split())
    assert (a.warm_steps, a.warm_batch_size) == (3000, 64) and "3000 × 64" in words


def test_the_speed_line_gives_the_paired_speedup_where_bench_timed_it(tmp_path):
    """bench.json as bench.py writes it: the rows' ratio always, the alternated pair's only where it ran
    (bench.json files written before the fortieth session have no pair)."""
    bench = dict(plan=[dict(model="ad-e2e-jepa", vocab=256, time_s=1.0, rollout_gflops=80.0, mfu=0.5),
                       dict(model="jepa-wm", vocab=256, time_s=46.0, rollout_gflops=40.0, mfu=0.25)],
                 speedup_vs_jepa_wm={"256": 46.0}, matmul_gflops_float32=160.0, matmul_gflops_bfloat16=1.0,
                 train=dict(step_s=0.2, samples_per_s=320.0, mfu_fp32=0.3), peak_memory_mb=2000.0, dtype="fp32")
    write(tmp_path / "bench.json", bench)
    line = [l for l in R.report(str(tmp_path))[1].splitlines() if l.startswith("Speedup over JEPA-WM")]
    assert line == [line[0]] and "46.0x at N = 256;" in line[0] and "paired" not in line[0]
    bench["paired_speedup_vs_jepa_wm"] = {"vocab": 256, "eager": dict(ad_e2e_jepa_s=1.0, jepa_wm_s=43.0, speedup=43.04)}
    write(tmp_path / "bench.json", bench)
    line = [l for l in R.report(str(tmp_path))[1].splitlines() if l.startswith("Speedup over JEPA-WM")][0]
    assert "46.0x at N = 256 (43.0x paired at N = 256);" in line
