"""data.py: pose algebra, windows, camera geometry, lights, determinism, vocabulary, bad input."""
import hashlib
import json
import os

import numpy as np
import pytest

import data as D
import forkrun


def test_action_pose_round_trip():
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(size=(5, 9, 3)) * [2, 0.5, 0.2], axis=1)
    poses[:, 0] = 0.0                                           # P_t = 0
    poses[..., 2] = D.wrap_angle(poses[..., 2])
    a = D.actions_from_poses(poses)                             # Eq. 3
    back = D.poses_from_actions(a)
    assert np.allclose(back, poses[:, 1:], atol=1e-9)
    # Relative is expressed in the frame of P_t: moving "forward" while facing +y is +dx.
    a1 = D.relative(np.array([3.0, 4.0, np.pi / 2]), np.array([3.0, 6.0, np.pi / 2]))
    assert np.allclose(a1, [2.0, 0.0, 0.0], atol=1e-12)


def test_lane_lookup_is_np_interp():
    """World.lane_xyh (the simulator's pure-Python lookup) returns the bits of the obvious numpy
    version: np.interp of the polyline and the heading of the segment s falls on."""
    cfg = D.DataConfig.tiny()
    w = D.World(D.build_map(3, cfg.world), cfg.world)
    rng = np.random.default_rng(0)
    for lid in range(0, len(w.lanes), 3):
        cum, p = w.cum[lid], w.lanes[lid]
        for s in np.concatenate([rng.uniform(-2, cum[-1] + 2, 40), cum[:5], cum[-2:], [0.0, -0.0]]):
            sc = min(max(s, 0.0), cum[-1])
            k = min(np.searchsorted(cum, sc, side="right") - 1, len(cum) - 2)
            d = p[k + 1] - p[k]
            want = (np.interp(sc, cum, p[:, 0]), np.interp(sc, cum, p[:, 1]), np.arctan2(d[1], d[0]))
            assert w.lane_xyh(lid, float(s)) == want


def test_curve_rule_is_the_numpy_formula():
    """World.curve_decel (the simulator's curve rule, visiting only the points slower than the car)
    returns the bits of the obvious numpy version over every point of the lane and the next one."""
    cfg = D.DataConfig.tiny()
    w = D.World(D.build_map(3, cfg.world), cfg.world)
    rng = np.random.default_rng(1)
    succ, seen = w.m["lane_succ"], {"none": 0, "some": 0}
    for li in range(len(w.lanes)):
        for ni in [-1] + [int(c) for c in succ[li] if c >= 0]:
            for si, vi in zip(rng.uniform(-2, w.length[li] + 2, 12), rng.uniform(0.5, 14.0, 12)):
                si, vi = float(si), float(vi)
                ds = np.concatenate([w.cum[li] - si] + ([w.cum[ni] + w.length[li] - si] if ni >= 0 else []))
                vl = np.concatenate([w.vlim[li]] + ([w.vlim[ni]] if ni >= 0 else []))
                sel = (ds > -1.0) & (ds < 50.0)
                want = None
                if (vl[sel] < vi).any():
                    want = float(((vl[sel] ** 2 - vi ** 2) / (2 * np.maximum(ds[sel], 1.0))).min())
                got = w.curve_decel(li, ni, si, vi)
                assert got == want, (li, ni, si, vi, got, want)
                seen["none" if want is None else "some"] += 1
    assert min(seen.values()) > 50, seen                # both outcomes are exercised


def test_windows_stay_inside_one_log(tiny_data):
    ds = D.Dataset(tiny_data, "train")
    starts = np.cumsum([0] + [(len(l["ego"]) - 1) // D.STEP + 1 for l in ds.logs])
    frame_log = np.searchsorted(starts, np.arange(starts[-1]), side="right") - 1
    assert (frame_log[ds.win] == ds.log_id[:, None]).all()     # never crosses a log boundary
    assert (np.diff(ds.win, axis=1) == 1).all()                 # consecutive 2 Hz frames
    assert np.allclose(ds.poses[:, D.K], 0.0)                   # P_t = 0 in the current frame
    # neighbours for EC are the scene 0.5 s earlier in the same log
    p = ds.prev[ds.prev >= 0]
    assert (ds.win[ds.prev >= 0, 0] - ds.win[p, 0] == 1).all()


def test_arc_trajectory_closed_forms():
    n = np.arange(1, D.F + 1) * D.STEP                          # 10 Hz step index of each 2 Hz pose
    dt = 1.0 / D.HZ_SIM
    # constant speed v and yaw rate w: x_n = v dt sum_{k<=n} cos(k a), a = w dt, a geometric sum
    v, w = 10.0, 0.2
    a = w * dt
    P = D.arc_trajectory(v, 0.0, w, w)
    c = v * dt * np.sin(n * a / 2) / np.sin(a / 2)
    assert np.allclose(P[:, 0], c * np.cos((n + 1) * a / 2), atol=1e-9)
    assert np.allclose(P[:, 1], c * np.sin((n + 1) * a / 2), atol=1e-9)
    assert np.allclose(P[:, 2], n * a, atol=1e-12)
    # braking from 4 m/s at 2 m/s^2 in a straight line: v_k = 4 - 0.2 k until k = 20, then 0
    P = D.arc_trajectory(4.0, -2.0, 0.0, 0.0)
    m = np.minimum(n, 20)
    assert np.allclose(P[:, 1:], 0.0)
    assert np.allclose(P[:, 0], dt * (4 * m - 0.1 * m * (m + 1)), atol=1e-9)
    # the explore family spans both turning directions and standstill-to-fast futures
    rng = np.random.default_rng(0)
    E = np.array([D.explore_future(rng) for _ in range(500)])
    assert E[:, -1, 2].min() < np.radians(-60) and E[:, -1, 2].max() > np.radians(60)
    dist = np.linalg.norm(E[:, -1, :2], axis=1)
    assert dist.min() < 2.0 and dist.max() > 35.0


def test_counterfactual_futures_are_true_renders(tmp_path):
    """A counterfactual window keeps its logged history and its future frames are the camera
    rendered from the counterfactual poses (checked against a fresh render through Dataset)."""
    root = str(tmp_path / "cf")
    cfg = D.DataConfig.tiny()
    cfg.counterfactual = 0.5
    D.build_dataset(root, cfg, workers=2, verbose=False)
    ds = D.Dataset(root, "train")
    n_log_frames = ds.win.max() + 1
    assert 0 < len(ds.cf_win) and ds.cf_win.shape[1] == D.WINDOW
    assert (ds.cf_win[:, D.K + 1:] >= n_log_frames).all()       # futures are appended frames
    assert np.allclose(ds.cf_poses[:, D.K], 0.0)
    assert np.allclose(D.actions_from_poses(ds.cf_poses), ds.cf_actions)
    for j in (0, len(ds.cf_win) - 1):
        i = int(np.flatnonzero((ds.win[:, :D.K + 1] == ds.cf_win[j, :D.K + 1]).all(1))[0])
        assert np.allclose(ds.cf_poses[j, :D.K + 1], ds.poses[i, :D.K + 1])   # the logged history
        for k in (0, D.F - 1):
            fresh = ds.render(i, ds.cf_poses[j, D.K + 1 + k][None], k + 1)[0]
            assert np.array_equal(fresh, ds.frames[ds.cf_win[j, D.K + 1 + k]])
    # opened lazily (train.py), the logged and counterfactual frames decode in the same order
    lazy = D.Dataset(root, "train", load_frames=False)
    assert np.array_equal(lazy.read_frames(np.arange(lazy.frame_shape[0])), ds.frames)
    # the counterfactual settings are part of the hash only when counterfactuals are on
    assert D.DataConfig(counterfactual_explore=0.1).settings_hash() == D.DataConfig().settings_hash()
    assert cfg.settings_hash() != D.DataConfig(**{**cfg.__dict__, "counterfactual_explore": 0.1}).settings_hash()


def test_camera_geometry():
    cam = D.Camera(D.CameraConfig(supersample=1))
    uv, z = cam.project(np.array([[d, 0.0, 0.0] for d in (5.0, 10.0, 20.0, 40.0, 80.0)]))
    assert np.allclose(uv[:, 0], cam.W / 2)                     # straight ahead: centre column
    assert (np.diff(uv[:, 1]) < 0).all()                        # rises with distance ...
    horizon = cam.cy - cam.f * np.tan(cam.pitch)
    assert (uv[:, 1] > horizon).all() and uv[-1, 1] - horizon < 3.0   # ... towards the horizon
    # and the pixel-to-ground lookup agrees with the projection
    v = int(uv[1, 1]); u = int(uv[1, 0])
    assert abs(cam.ground[v, u, 0] - 10.0) < 1.0 and abs(cam.ground[v, u, 1]) < 0.2


def test_ground_pixels_are_texel_or_grass_through_the_haze():
    """Camera.render on ground pixels alone: a one-colour texture gives every ground pixel that
    colour through the distance haze, a pose far off the map gives grass, and the other pixels
    are the sky and far haze, whatever the pose."""
    cam = D.Camera(D.CameraConfig(supersample=1))
    col, grass = np.array([10.0, 200.0, 50.0]), np.array([95.0, 125.0, 60.0])
    tex = np.broadcast_to(col.astype(np.uint8), (100, 100, 3)).copy()
    g = cam.is_ground
    for pose, want in (((0.0, 0.0, 0.4), col), ((1e5, 0.0, 0.0), grass)):   # inside the map's 1 km, far off it
        img = cam.render(tex, (-500.0, 500.0), 10.0, np.array(pose), np.zeros((0, 10)))
        ground = (want * cam.fog + cam.haze_fog).astype(np.uint8)           # (H, W, 3)
        assert np.array_equal(img[g], ground[g])
        assert np.array_equal(img[~g], cam.background.astype(np.uint8)[~g]) and g.mean() > 0.5 and (~g).any()


def test_mirrored_view_is_the_mirrored_world():
    """train.py --mirror flips frames left-right and motion Y -> -Y: that is only right if the
    camera's view of the mirrored world (ground texture, boxes and pose mirrored in Y) is the
    flipped view of the world. Exact for the ground; the boxes' polygon fill rounds edge pixels
    differently on the two sides."""
    cam = D.Camera(D.CameraConfig())
    rng = np.random.default_rng(0)
    n, L = 200, 50.0                                              # bounds symmetric in Y: row iy <-> n-1-iy
    tex = rng.integers(0, 255, (n, n, 3)).astype(float)
    boxes = np.array([[12.0, 3.0, 0.3, 4.5, 1.9, 0.0, 1.5, 200, 30, 30],       # [x, y, th, l, w, z0, z1, rgb]
                      [25.0, -4.0, -0.2, 4.5, 1.9, 0.0, 1.5, 30, 60, 180],
                      [8.0, -2.5, 0.0, 0.3, 0.3, 0.0, 4.6, 230, 230, 30]])
    pose, M = np.array([-3.0, 1.2, 0.15]), np.array([1.0, -1.0, -1.0])
    mirrored = boxes * np.r_[1, -1, -1, np.ones(7)]
    for b, bm in ((boxes[:0], mirrored[:0]), (boxes, mirrored)):
        img = cam.render(tex, (-L, L), 2 * L / n, pose, b).astype(int)
        imgm = cam.render(tex[::-1], (-L, L), 2 * L / n, pose * M, bm).astype(int)
        d = np.abs(img[:, ::-1] - imgm).max(-1)                   # (H, W)
        assert (d == 0).mean() > (0.999999 if not len(b) else 0.98), (d == 0).mean()
        assert (img[:, ::-1] != img).any()                        # the view itself is not symmetric


def test_traffic_light_pixel_follows_state():
    wc, cc = D.WorldConfig(grid=3, n_agents=0), D.CameraConfig()
    m = D.build_map(7, wc)
    m["boxes"] = m["boxes"][:0]                                  # nothing to occlude the light
    w = D.World(m, wc, cc)
    head = m["light_heads"][0]
    pose = np.array([head[0] - 30.0, head[1], 0.0])               # 30 m before it, facing it
    cam = w.camera()
    uv, _ = cam.project(np.array([[30.0, 0.0, 4.6]]))
    u, v = (uv[0] / cc.supersample).astype(int)
    lights = np.zeros(len(m["light_heads"]), int)
    expect = {D.GREEN: 1, D.RED: 0}                               # dominant channel
    for state, ch in expect.items():
        img = w.render(pose, np.zeros((0, 5)), np.zeros((0, 3)), lights + state)
        px = img[v, u].astype(int)
        assert px.argmax() == ch, (state, px)
    yellow = w.render(pose, np.zeros((0, 5)), np.zeros((0, 3)), lights + D.YELLOW)[v, u].astype(int)
    assert yellow[0] > 150 and yellow[1] > 120 and yellow[2] < 100


def _tree_digest(root):
    h = hashlib.sha256()
    for dp, dn, fn in sorted(os.walk(root)):
        if os.path.relpath(dp, root).split(os.sep)[0] == "cache":   # derived features other tests may write
            continue
        dn.sort()
        for f in sorted(fn):
            p = os.path.join(dp, f)
            h.update(os.path.relpath(p, root).encode())
            if f == "dataset.json":                               # timings differ run to run
                meta = json.load(open(p)); meta.pop("seconds")
                h.update(json.dumps(meta, sort_keys=True).encode())
            else:
                h.update(open(p, "rb").read())
    return h.hexdigest()


def test_determinism_and_worker_count(tiny_data, tmp_path):
    other = str(tmp_path / "again")
    D.build_dataset(other, D.DataConfig.tiny(), workers=1, verbose=False)   # 1 worker vs 2
    assert _tree_digest(other) == _tree_digest(tiny_data)
    v1 = D.build_vocab(D.Dataset(other, "train").poses[:, D.K + 1:], 16, seed=3)
    v2 = D.build_vocab(D.Dataset(other, "train").poses[:, D.K + 1:], 16, seed=3)
    assert np.array_equal(v1, v2)


def test_vocab_is_the_textbook_kmeans(tiny_data):
    # build_vocab's fast paths (k-means++ distances over the transposed points, the chunked Lloyd
    # distances with the -2 inside the matmul) against k-means written the plain way: the same
    # draws from the same generator, so the same anchors
    fut = D.Dataset(tiny_data, "train", load_frames=False).poses[:, D.K + 1:]
    X, k = fut.reshape(len(fut), -1).astype(np.float64), 64
    rng = np.random.default_rng(5)
    C = np.empty((k, X.shape[1]))
    C[0] = X[rng.integers(len(X))]
    d2 = ((X - C[0]) ** 2).sum(1)
    for j in range(1, k):
        C[j] = X[rng.choice(len(X), p=d2 / d2.sum())]
        d2 = np.minimum(d2, ((X - C[j]) ** 2).sum(1))
    for _ in range(25):
        dist = ((X[:, None] - C[None]) ** 2).sum(-1)                       # (S, k)
        assign = dist.argmin(1)
        counts = np.bincount(assign, minlength=k)
        sums = np.zeros_like(C)
        np.add.at(sums, assign, X)
        empty = np.flatnonzero(counts == 0)
        C = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], C)
        C[empty] = X[np.argsort(-dist[np.arange(len(X)), assign])[:len(empty)]]
    V = C.reshape(k, D.F, 3)
    want = V[np.argsort(D.endpoint_angle(V), kind="stable")]
    assert np.allclose(D.build_vocab(fut, k, seed=5), want, rtol=0, atol=1e-9)


def test_vocab_sort_and_subsample(tiny_data):
    V = D.load_vocab(tiny_data)
    assert V.shape == (64, D.F, 3)
    key = D.endpoint_angle(V)
    assert (np.diff(key) >= 0).all()                              # sorted by endpoint angle
    fake = np.concatenate([np.zeros((1, D.F, 3)), V])             # a stop anchor sorts first
    fake = fake[np.argsort(D.endpoint_angle(fake), kind="stable")]
    for n in (1, 8, 17, 64):
        sub = D.subsample_vocab(fake, n)
        assert len(sub) == n
        idx = [int(np.flatnonzero((fake == s).all((1, 2)))[0]) for s in sub]
        assert idx == sorted(idx)
        if n > 1:
            gaps = np.diff(idx)
            assert gaps.max() - gaps.min() <= 1                    # evenly spaced
            assert np.linalg.norm(sub[0, -1, :2]) < D.STOP_RADIUS   # the stop is kept
    with pytest.raises(D.DataError, match="larger than the vocabulary"):
        D.subsample_vocab(V, 65)
    with pytest.raises(D.DataError, match="positive integer"):
        D.subsample_vocab(V, 0)
    with pytest.raises(D.DataError, match="clusters"):
        D.build_vocab(np.zeros((10, D.F, 3)), 11)


def test_bad_input(tmp_path, tiny_data):
    with pytest.raises(D.DataError, match="does not exist"):
        D.build_dataset(str(tmp_path / "missing" / "x"), D.DataConfig.tiny(), verbose=False)
    with pytest.raises(D.DataError, match="cannot be rendered"):
        D.build_dataset(str(tmp_path / "x"), D.DataConfig.tiny().__class__(camera=D.CameraConfig(height=10)),
                        verbose=False)
    bad = tmp_path / "corrupt"
    bad.mkdir()
    (bad / "dataset.json").write_text("{not json")
    with pytest.raises(D.DataError, match="corrupt"):
        D.build_dataset(str(bad), D.DataConfig.tiny(), verbose=False)
    with pytest.raises(D.DataError, match="no readable dataset"):
        D.Dataset(str(tmp_path / "nothing"), "train")
    cfg = D.DataConfig.tiny(); cfg.vocab_size = 10 ** 6
    with pytest.raises(D.DataError, match="larger than the"):
        D.build_dataset(str(tmp_path / "big"), cfg, verbose=False)
    assert not any(p.name.startswith("big") for p in tmp_path.iterdir() if p.name == "big")  # nothing left looking complete


def test_tiny_cli_builds_and_loads(tmp_path, script_error):
    out = str(tmp_path / "cli")
    r = forkrun.run("data.py", "--tiny", "--out", out, "--workers", "2")
    assert r.returncode == 0, r.stderr
    ds = D.Dataset(out, "test")
    assert len(ds) > 0 and ds.frames.shape[1:] == (64, 128, 3)
    err = script_error("data.py", "--out", tmp_path / "no" / "such")
    assert "does not exist" in err and len(err.strip().splitlines()) == 1
    # --train-maps adds training maps and leaves the val/test maps as they were (runs compare).
    more = str(tmp_path / "cli3")
    r = forkrun.run("data.py", "--tiny", "--out", more, "--train-maps", "3")
    assert r.returncode == 0, r.stderr
    a, b = D.Dataset(out, "train", load_frames=False), D.Dataset(more, "train", load_frames=False)
    assert len(b.logs) == 3 * len(a.logs) // 2
    assert np.array_equal(D.Dataset(more, "test").frames, ds.frames)
    assert "--train-maps 0" in script_error("data.py", "--tiny", "--out", more, "--train-maps", "0")
    # --train-logs-per-map trades logs for maps at a fixed size; its bad value is named.
    fewer = str(tmp_path / "cli4")
    r = forkrun.run("data.py", "--tiny", "--out", fewer, "--train-maps", "4", "--train-logs-per-map", "1")
    assert r.returncode == 0, r.stderr
    c = D.Dataset(fewer, "train", load_frames=False)
    assert len(c.logs) == len(a.logs) and len({name.rsplit("_", 1)[0] for name in c.meta["logs"]["train"]}) == 4
    assert "--train-logs-per-map 0" in script_error("data.py", "--tiny", "--out", fewer, "--train-logs-per-map", "0")
