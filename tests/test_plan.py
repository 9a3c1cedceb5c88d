"""plan.py: an oracle world model finds the ground truth; batched planning equals one-by-one;
the script runs end to end and rejects bad input; it keeps freed memory (glibc)."""
import json
import os
import platform
import subprocess
import sys

import numpy as np
import pytest
import torch

import data as D
import forkrun
import plan as P
from model import ModelConfig, WorldModel


class OracleWM(torch.nn.Module):
    """A 'world model' whose latent is the final pose it reaches: rollout composes the
    candidate's actions exactly, and embed(goal frame) returns the ground truth's final pose."""

    def __init__(self, gt_final):
        super().__init__()
        self.register_buffer("action_mean", torch.zeros(3))
        self.gt_final = torch.tensor(gt_final, dtype=torch.float32)

    def embed(self, x):                                     # (1, K+2, 3, H, W) -> (1, K+2, 1, 1, 3)
        z = torch.zeros(x.shape[0], x.shape[1], 1, 1, 3)
        z[:, -1, 0, 0] = self.gt_final                      # the goal frame's latent
        return z

    def rollout(self, z_ctx, a_ctx, acts):                  # exact dynamics in pose space
        poses = D.poses_from_actions(acts.double().numpy())
        out = torch.zeros(len(acts), acts.shape[1], 1, 1, 3)
        out[:, :, 0, 0] = torch.from_numpy(poses).float()
        return out

    plan_rollout = rollout                                  # plan_costs' default path


def test_oracle_world_model_finds_the_ground_truth(tiny_data):
    ds = D.Dataset(tiny_data, "test")
    vocab = D.subsample_vocab(D.load_vocab(tiny_data), 32)
    hits, picks_ok = [], []
    for i in range(0, len(ds), 5):
        gt = ds.poses[i, D.K + 1:]
        cand = np.concatenate([vocab, gt[None]])
        frames = ds.frames[ds.win[i, [0, 1, 2, 3, D.K + D.F]]]
        costs = P.plan_costs(OracleWM(gt[-1]), frames, ds.actions[i, :D.K], cand)
        hits.append(int((costs[:-1] <= costs[-1]).sum()) == 0)         # rank 0: top-1
        # the pick among the vocabulary is the candidate with the closest final pose (Eq. 14)
        d = ((vocab[:, -1] - gt[-1]) ** 2).sum(1)
        picks_ok.append(np.argmin(costs[:-1]) == np.argmin(d))
    assert all(hits) and all(picks_ok)


def small_model_and_scene(tiny_data):
    """A random two-block model (AdaLN initialized small, so the actions matter from the start), the
    tiny test split's first scene (its K+1 context frames and goal frame, its K logged actions) and
    16 candidates."""
    torch.manual_seed(0)
    cfg = ModelConfig(enc_dim=32, enc_depth=1, enc_heads=2, pred_dim=32, pred_depth=2, pred_heads=2,
                      adaln_init="small")
    ds = D.Dataset(tiny_data, "test")
    cand = D.subsample_vocab(D.load_vocab(tiny_data), 16)
    return WorldModel(cfg).eval(), ds.frames[ds.win[0, P.SCENE]], ds.actions[0, :D.K], cand


def test_batched_planning_equals_one_by_one(tiny_data):
    m, frames, acts, cand = small_model_and_scene(tiny_data)
    a = P.plan_costs(m, frames, acts, cand, batch=1024)
    b = P.plan_costs(m, frames, acts, cand, batch=1)
    assert np.allclose(a, b, rtol=1e-4, atol=1e-5) and np.std(a) > 0


def test_a_shorter_context_reads_only_the_last_frames(tiny_data):
    # --context C: the costs depend on the last C context frames and their C-1 actions alone (older
    # frames and actions replaced by noise change nothing, bit for bit; with all K+1 they change the
    # costs), and the cached planner equals the plain rollout at every window length
    m, frames, a, cand = small_model_and_scene(tiny_data)
    rng = np.random.default_rng(0)
    for c in range(1, D.K + 2):
        noisy_f, noisy_a = frames.copy(), a.copy()
        noisy_f[:D.K + 1 - c] = rng.integers(0, 256, noisy_f[:D.K + 1 - c].shape, dtype=np.uint8)
        noisy_a[:D.K + 1 - c] = rng.normal(size=noisy_a[:D.K + 1 - c].shape)
        got = P.plan_costs(m, frames, a, cand, context=c)
        assert np.std(got) > 0
        assert np.allclose(got, P.plan_costs(m, frames, a, cand, context=c, plain=True), rtol=1e-4, atol=1e-5), c
        if c <= D.K:
            assert np.array_equal(got, P.plan_costs(m, noisy_f, noisy_a, cand, context=c)), c
    assert np.array_equal(got, P.plan_costs(m, frames, a, cand))                    # C = K+1 is the default
    noisy_f[0] = 255 - frames[0]                                                     # the oldest frame and action
    noisy_a[0] = a[0] + 0.5
    assert not np.allclose(got, P.plan_costs(m, noisy_f, noisy_a, cand), rtol=1e-3)  # matter with all K+1
    with pytest.raises(ValueError, match="--context 0"):
        P.plan_costs(m, frames, a, cand, context=0)


def test_summarize_with_a_shared_scene_cache_equals_fresh_scenes(tiny_data):
    # plan.py scores its rows against one cache of ScoringScenes (the expert's human-filter
    # scores cached inside them); every row must score as if its scenes were built afresh.
    ds = D.Dataset(tiny_data, "test", load_frames=False)
    vocab = D.subsample_vocab(D.load_vocab(tiny_data), 16)
    rng = np.random.default_rng(0)
    scenes = np.arange(len(ds))
    rows = [{int(i): vocab[rng.integers(len(vocab))] for i in scenes} for _ in range(3)]
    built = {}
    shared = [P.summarize(ds, scenes, r, built=built) for r in rows]
    assert shared == [P.summarize(ds, scenes, r) for r in rows]
    assert len(built) >= len(scenes) and shared[0] != shared[1]


def test_candidate_actions_round_trip():
    V = np.cumsum(np.random.default_rng(0).normal(size=(4, D.F, 3)) * [2, .3, .05], axis=1)
    assert np.allclose(D.poses_from_actions(P.candidate_actions(V)), V)


def test_plan_script_end_to_end(tiny_data, tiny_ckpt, tmp_path, script_error, parallel):
    js = str(tmp_path / "r.json")

    def plan(*flags):
        return forkrun.run("plan.py", "--ckpt", tiny_ckpt, "--data", tiny_data, "--vocab", "16", *flags)
    # the planning run, the distance sweep and a --cost mahalanobis run side by side (independent
    # runs of one thread each)
    js_m = str(tmp_path / "m.json")
    r, r_sweep, r_m = parallel(lambda: plan("--perfect-scenes", "2", "--viz", "1", "--json", js),
                               lambda: plan("--distance-sweep", "2"),
                               lambda: plan("--cost", "mahalanobis", "--cost-windows", "40", "--scenes", "10",
                                            "--perfect-scenes", "0", "--json", js_m))
    assert r.returncode == 0, r.stderr[-3000:]
    assert r_m.returncode == 0, r_m.stderr[-3000:]
    res, res_m = json.load(open(js)), json.load(open(js_m))
    assert res["cost"] == "l2" and res_m["cost"] == "mahalanobis (40 windows, shrink 0.5)"
    rank = dict(zip(res["per_scene"]["scene"], res["per_scene"]["gt_rank"]))     # the l2 run's, by scene
    assert [rank[i] for i in res_m["per_scene"]["scene"]] != res_m["per_scene"]["gt_rank"]
    for k in ("epdms", "epdms_dagger", "nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "fde", "dx", "dy",
              "dtheta_deg", "goal_dist", "hit1", "hit5", "time_s", "scenes", "vocab", "model", "ckpt", "baselines"):
        assert k in res, k
    assert res["vocab"] == 16 and "pose oracle" in res["baselines"]
    assert res["baselines"]["pose oracle"]["fde"] <= res["fde"] + 1e-9      # the vocabulary's best FDE
    assert any(f.startswith("plan_viz_") for f in os.listdir(os.path.dirname(tiny_ckpt)))
    assert r_sweep.returncode == 0 and "mean |argmin s - 1|: learned" in r_sweep.stdout, r_sweep.stderr[-2000:]
    for bad, msg in ((["--vocab", "100000"], "larger than the vocabulary"), (["--vocab", "0"], "positive integer"),
                     (["--batch", "0"], "--batch 0"), (["--context", "5"], "1 to K+1 = 4 context frames"),
                     (["--vocab", "16", "--cost", "mahalanobis", "--cost-windows", "1"], "at least 2 windows"),
                     (["--vocab", "16", "--cost", "mahalanobis", "--cost-shrink", "1.5"], "a shrinkage in [0, 1]"),
                     (["--ckpt", str(tmp_path / "none.pt")], "does not exist")):
        err = script_error("plan.py", "--ckpt", tiny_ckpt, "--data", tiny_data, *bad)
        assert msg in err, (bad, err)


def test_a_sweep_plans_each_size_as_its_own_run(tiny_data, tiny_ckpt, tmp_path, script_error, parallel):
    # One pass over sizes 16, 32 and 64 (the whole tiny vocabulary, so every size's candidates are
    # among them) against a run of size 32 alone. In calls of 16 candidates both pass the predictor
    # the same shapes (64 + 1 and 32 + 1 rows: calls of 16 and one of 1), so size 32's costs, and
    # so its picks, ranks, scores and reference rows, must be the separate run's bit for bit.
    flags = ["--ckpt", tiny_ckpt, "--data", tiny_data, "--scenes", "6", "--perfect-scenes", "2",
             "--plain-rollout", "--batch", "16", "--dtype", "fp32"]
    def plan(*more):
        return forkrun.run("plan.py", *flags, *more)
    # the two runs side by side (one thread each)
    for r in parallel(lambda: plan("--vocab", "16,32,64", "--json", str(tmp_path / "sweep{vocab}.json")),
                      lambda: plan("--vocab", "32", "--json", str(tmp_path / "alone.json"),
                                   "--costs", str(tmp_path / "costs.npz"))):
        assert r.returncode == 0, r.stderr[-3000:]
    sweep = {n: json.load(open(tmp_path / f"sweep{n}.json")) for n in (16, 32, 64)}
    alone = json.load(open(tmp_path / "alone.json"))
    assert [sweep[n]["vocab"] for n in (16, 32, 64)] == [16, 32, 64]
    assert sweep[32]["time_s"] is None and sweep[32]["sweep"]["candidates"] == 64 and alone["time_s"] > 0
    for k in set(alone) - {"time_s"}:
        assert sweep[32][k] == alone[k], k
    c = np.load(tmp_path / "costs.npz")                  # the costs behind the picks and the ranks
    assert c["costs"].shape == (6, 33) and list(c["scene"]) == alone["per_scene"]["scene"]
    assert list(c["costs"][:, :-1].argmin(1)) == alone["per_scene"]["pick"]
    assert list((c["costs"][:, :-1] <= c["costs"][:, -1:]).sum(1)) == alone["per_scene"]["gt_rank"]
    assert np.array_equal(c["anchor"], D.subsample_index(64, 32))
    assert len(alone["per_scene"]["fde"]) == len(alone["per_scene"]["epdms"]) == alone["scenes"] == 6
    assert np.isclose(np.mean(alone["per_scene"]["fde"]), alone["fde"])          # the mean of its scenes
    assert np.isclose(np.mean(alone["per_scene"]["epdms"]), alone["epdms"])
    # size 64 is the whole vocabulary, which holds every smaller size's candidates: its pose oracle
    # (the nearest candidate to the true final pose) is at least as close as theirs
    assert sweep[64]["baselines"]["pose oracle"]["fde"] <= min(sweep[n]["baselines"]["pose oracle"]["fde"]
                                                                for n in (16, 32)) + 1e-12
    for bad, msg in ((["--vocab", "16,16"], "listed twice"), (["--vocab", "16,x"], "comma-separated list"),
                     (["--vocab", "16,100000"], "larger than the vocabulary"),
                     (["--vocab", "16,32", "--json", str(tmp_path / "one.json")], "{vocab}"),
                     (["--vocab", "16,32", "--distance-sweep", "2"], "give one --vocab")):
        err = script_error("plan.py", "--ckpt", tiny_ckpt, "--data", tiny_data, *bad)
        assert msg in err, (bad, err)


def test_ensemble_costs_by_hand():
    # one model: its costs as they are (a single checkpoint plans as without ensembles)
    c = np.array([[3.0, 1.0, 2.0, 1.5]], dtype=np.float32)
    assert P.ensemble_costs(c) is not None and np.array_equal(P.ensemble_costs(c), c[0])
    # two models: candidates 1, 2, 3 (and the truth last); model b is model a reversed, on another scale.
    # a's z-scores over the 3 candidates (mean 2, std sqrt(2/3)) are (-1, 0, 1) * sqrt(3/2), b's the reverse:
    # they cancel, and the truth gets (1.5 - 2) / sqrt(2/3) + (400 - 200) / (100 sqrt(2/3)) = 1.5 sqrt(3/2)
    a, b = [1.0, 2.0, 3.0, 1.5], [300.0, 200.0, 100.0, 400.0]
    assert np.allclose(P.ensemble_costs([a, b]), [0, 0, 0, 1.5 * np.sqrt(1.5)])
    # each model's scale and offset drop out; a model with one cost for all candidates adds nothing
    r = np.random.default_rng(0).normal(size=(3, 9))
    assert np.allclose(P.ensemble_costs(r), P.ensemble_costs(r * [[1], [50], [1e-3]] + [[7], [-2], [0]]))
    assert np.allclose(P.ensemble_costs(np.vstack([r, np.full(9, 4.0)])), P.ensemble_costs(r))


def test_an_ensemble_plans_with_its_models_standardized_costs(tiny_data, tiny_ckpt, tmp_path, script_error,
                                                             parallel):
    # a second "run": the tiny model with its predictor's weights perturbed (a different world model
    # of the same config, without paying a second training)
    ck = torch.load(tiny_ckpt, map_location="cpu", weights_only=False)
    g = torch.Generator().manual_seed(0)
    for k, v in ck["model"].items():
        if k.startswith("predictor.") and v.is_floating_point():
            v += 0.05 * torch.randn(v.shape, generator=g)
    other = str(tmp_path / "b" / "ckpt.pt")
    os.makedirs(os.path.dirname(other))
    torch.save(ck, other)
    # with --cost mahalanobis: each model whitens with its own error covariance
    flags = ["--data", tiny_data, "--scenes", "4", "--perfect-scenes", "2", "--vocab", "16", "--dtype", "fp32",
             "--cost", "mahalanobis", "--cost-windows", "8"]

    def plan(ckpt, name):
        return forkrun.run("plan.py", "--ckpt", ckpt, *flags, "--json", str(tmp_path / f"{name}.json"),
                           "--costs", str(tmp_path / f"{name}.npz"))
    for r in parallel(lambda: plan(tiny_ckpt, "a"), lambda: plan(f"{tiny_ckpt},{other}", "ens")):
        assert r.returncode == 0, r.stderr[-3000:]
    a, ens = np.load(tmp_path / "a.npz"), np.load(tmp_path / "ens.npz")
    res, res_a = json.load(open(tmp_path / "ens.json")), json.load(open(tmp_path / "a.json"))
    each = ens["model_costs"]                                    # (2, S, 17): each model's own costs
    assert each.shape == (2, 4, 17) and list(ens["ckpts"]) == [tiny_ckpt, other]
    assert np.array_equal(each[0], a["costs"])                   # the first model's: its own run's
    assert not np.allclose(each[1], each[0])                     # the second is another model
    # the ensemble's costs: each model's standardized over the 16 candidates (numpy's mean and std), summed
    z = sum((c - c[:, :-1].mean(1, keepdims=True)) / c[:, :-1].std(1, keepdims=True) for c in each.astype(float))
    assert np.allclose(ens["costs"], z)
    assert list(z[:, :-1].argmin(1)) == res["per_scene"]["pick"]
    assert list((z[:, :-1] <= z[:, -1:]).sum(1)) == res["per_scene"]["gt_rank"]
    assert res["ensemble"] == 2 and res_a["ensemble"] == 1 and res["ckpt"] == f"{tiny_ckpt},{other}"
    assert res["baselines"]["constant velocity"] == res_a["baselines"]["constant velocity"]
    assert "perfect world model (2 sc.)" in res["baselines"] and -1 <= res["cost_rank_corr"] <= 1
    for bad, msg in ((["--ckpt", f"{tiny_ckpt},{tiny_ckpt}"], "listed twice"),
                     (["--ckpt", f"{tiny_ckpt},{other}", "--distance-sweep", "2"], "give one --ckpt"),
                     (["--ckpt", f"{tiny_ckpt},{tmp_path / 'none.pt'}"], "does not exist")):
        err = script_error("plan.py", "--data", tiny_data, "--vocab", "16", *bad)
        assert msg in err, (bad, err)


def test_rank_corr_and_distance_sweep(tiny_data):
    a = np.array([3.0, 1.0, 2.0, 5.0])
    assert np.isclose(P.rank_corr(a, 10 * a + 1), 1.0) and np.isclose(P.rank_corr(a, -a), -1.0)
    # the perfect world model's cost of the true path (s = 1) is exactly 0: the render at the true
    # final pose IS the goal frame, so its argmin is s = 1 in every scene
    torch.manual_seed(0)
    m = WorldModel(ModelConfig(enc_dim=32, enc_depth=1, enc_heads=2, pred_dim=32, pred_depth=1, pred_heads=2)).eval()
    ds = D.Dataset(tiny_data, "test")
    far = [i for i in range(len(ds)) if np.linalg.norm(ds.poses[i, -1, :2]) > 10.0][:3]
    r = P.distance_sweep(m, ds, far, torch.autocast("cpu", enabled=False))
    assert r["scenes"] == len(far) > 0
    assert r["argmin_err_perfect"] == 0.0 and r["perfect"][r["scales"].index(1.0)] == 0.0
    assert max(r["learned"]) <= 1.0 + 1e-6 and len(r["learned"]) == len(r["scales"])
    assert np.isclose(r["argmin_err_chance"], 3 / 11)   # 2 (0.1 + ... + 0.5) / 11 over the 11 scales


def test_model_label_names_a_warm_start_checkpoint_as_single_step():
    # hand-built checkpoints: a --rollout run's checkpoint from its warm start is a single-step model
    def ckpt(rollout, phases):
        return {"config": {"rollout": rollout}, "history": [{"phase": p} for p in phases]}
    assert P.model_label("ad-e2e-jepa", ckpt(True, ["warm", "warm"])) == "ad-e2e-jepa"
    assert P.model_label("ad-e2e-jepa", ckpt(True, ["warm", "main"])) == "ad-e2e-jepa + rollout"
    assert P.model_label("ad-e2e-jepa", ckpt(True, ["main"])) == "ad-e2e-jepa + rollout"      # --warm-steps 0 or --init
    assert P.model_label("ad-e2e-jepa", ckpt(False, ["main"])) == "ad-e2e-jepa"


def test_auto_dtype_is_bf16_only_where_the_hardware_multiplies_bf16(monkeypatch):
    # without AMX or AVX512-BF16, bf16 matmuls are emulated and slower than fp32 (README Planning)
    for caps, want in (({"amx_bf16": True, "avx512_bf16": False}, "bf16"), ({"avx512_bf16": True}, "bf16"),
                       ({"amx_bf16": False, "avx512_bf16": False, "avx512_f": True}, "fp32"), ({}, "fp32")):
        monkeypatch.setattr(torch.cpu, "get_capabilities", lambda caps=caps: caps)
        assert P.resolve_dtype("auto", "cpu") == want, caps
        assert P.resolve_dtype("bf16", "cpu") == "bf16" and P.resolve_dtype("fp32", "cpu") == "fp32"
    for ok, want in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda ok=ok: ok)
        assert P.resolve_dtype("auto", "cuda:0") == want
    assert P.resolve_dtype("auto", "mps") == "fp32"


# A fresh process allocates three 30 MB blocks from its heap, touches them, frees them, and prints
# by how many MB the heap shrank (memory the next rollout would page-fault in again).
_HEAP_PROBE = """
import ctypes
{setup}
libc = ctypes.CDLL(None)
libc.sbrk.restype, libc.sbrk.argtypes = ctypes.c_void_p, [ctypes.c_ssize_t]
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes, libc.memset.argtypes = [ctypes.c_void_p], [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
n = 30 << 20
p = libc.malloc(n); libc.memset(p, 1, n); libc.free(p)   # glibc's default: mapped, and its threshold -> 30 MB
blocks = [libc.malloc(n) for _ in range(3)]
top = libc.sbrk(0)
assert all(q < top for q in blocks), "the blocks are not in the heap"
for q in blocks: libc.memset(q, 1, n)
for q in blocks: libc.free(q)
print((top - libc.sbrk(0)) >> 20)
"""


def test_keep_freed_memory_stops_glibc_giving_the_heap_back():
    # plan.keep_freed_memory's thresholds, observed through the program break: by default glibc
    # trims 90 MB of free heap top (above twice its 30 MB threshold); after the call it keeps them.
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc's malloc settings")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def shrank(setup):
        r = subprocess.run([sys.executable, "-c", _HEAP_PROBE.format(setup=setup)], capture_output=True,
                           text=True, cwd=root, timeout=120)
        assert r.returncode == 0, r.stderr
        return int(r.stdout)
    assert shrank("") >= 60                                                # the control: given back
    assert shrank("import plan; assert plan.keep_freed_memory()") == 0     # kept for the next call


def test_whitening_from_errors_against_numpy():
    # Sigma_s = (1 - s) cov + s diag(cov), computed independently with numpy; A must satisfy
    # A Sigma_s A = I and ||e A||^2 = e Sigma_s^-1 e^T, and s = 1 must whiten each coordinate alone.
    rng = np.random.default_rng(0)
    L = rng.normal(size=(6, 6)) * [3.0, 1.0, 0.3, 0.1, 1.0, 2.0]
    E = rng.normal(size=(400, 6)) @ L.T + 0.5                          # correlated, anisotropic, biased errors
    cov = np.cov(E.T)
    for s in (0.0, 0.5):
        S = (1 - s) * cov + s * np.diag(np.diag(cov))
        A = P.whitening_from_errors(torch.from_numpy(E), s).double().numpy()
        assert np.allclose(A, A.T, atol=1e-5) and np.allclose(A @ S @ A, np.eye(6), atol=1e-4)
        e = rng.normal(size=(5, 6))
        assert np.allclose(((e @ A) ** 2).sum(1), np.einsum("ni,ij,nj->n", e, np.linalg.inv(S), e), rtol=1e-4)
    A1 = P.whitening_from_errors(torch.from_numpy(E), 1.0).double().numpy()
    assert np.allclose(A1, np.diag(1 / E.std(0, ddof=1)), rtol=1e-5, atol=1e-6)
    for bad, msg in (((E, 1.5), "[0, 1]"), ((E[:1], 0.5), "n >= 2"), ((np.zeros((10, 3)), 0.0), "singular")):
        try:
            P.whitening_from_errors(torch.from_numpy(bad[0]), bad[1])
        except ValueError as err:
            assert msg in str(err), (msg, err)
        else:
            raise AssertionError(f"whitening_from_errors accepted {msg}")


def test_mahalanobis_costs_and_error_whitening_by_hand(tiny_data):
    # (1) plan_costs with a whitening A is the L2 cost of the residuals times A (A = I: Eq. 13 itself);
    # (2) error_whitening's batched errors equal a window-by-window loop through the same calls.
    torch.manual_seed(0)
    m = WorldModel(ModelConfig(enc_dim=32, enc_depth=1, enc_heads=2, pred_dim=32, pred_depth=2, pred_heads=2,
                               adaln_init="small")).eval()
    ds = D.Dataset(tiny_data, "test")
    cand = D.subsample_vocab(D.load_vocab(tiny_data), 8)
    frames = ds.frames[ds.win[0, [0, 1, 2, 3, D.K + D.F]]]
    Dz = int(np.prod(m.cfg.latent_grid)) * m.cfg.latent_dim
    l2 = P.plan_costs(m, frames, ds.actions[0, :D.K], cand)
    assert np.allclose(P.plan_costs(m, frames, ds.actions[0, :D.K], cand, whiten=torch.eye(Dz)), l2, rtol=1e-6)
    w = torch.linspace(0.1, 3.0, Dz)
    with torch.no_grad():
        z = m.embed(torch.from_numpy(frames).permute(0, 3, 1, 2)[None])
        zh = m.rollout(z[:, :D.K + 1], torch.from_numpy(ds.actions[0, :D.K]).float()[None],
                       torch.from_numpy(P.candidate_actions(cand)).float())
    want = ((zh[:, -1] - z[:, D.K + 1]).flatten(1) ** 2 * w ** 2).sum(1).numpy()
    got = P.plan_costs(m, frames, ds.actions[0, :D.K], cand, whiten=torch.diag(w))
    assert np.allclose(got, want, rtol=1e-4) and not np.allclose(got, l2, rtol=1e-2)
    tr = D.Dataset(tiny_data, "train", load_frames=False)
    n = 10
    errors = []
    with torch.no_grad():
        for i in P.evenly_spaced(np.arange(len(tr)), n):
            fr = tr.read_frames(tr.win[i, [0, 1, 2, 3, D.K + D.F]])
            z = m.embed(torch.from_numpy(fr).permute(0, 3, 1, 2)[None])
            a = torch.from_numpy(tr.actions[i]).float()[None]
            errors.append((z[:, -1] - m.rollout(z[:, :D.K + 1], a[:, :D.K], a[:, D.K:])[:, -1]).flatten(1))
    by_hand = P.whitening_from_errors(torch.cat(errors), 0.5)
    assert torch.allclose(P.error_whitening(m, tr, n, 0.5, batch=3), by_hand, rtol=1e-3, atol=1e-3)
    dense = WorldModel(ModelConfig(variant="jepa-wm")).eval()      # 16,384 numbers per latent frame
    try:
        P.error_whitening(dense, tr, n)
    except ValueError as err:
        assert "--cost l2" in str(err)
    else:
        raise AssertionError("error_whitening accepted a dense latent")
