"""Hand-built scenes with known EPDMS sub-metric outcomes (numpy only, a few seconds on a CPU).

The world: a straight two-way road along x, y ∈ [−3.5, 3.5] m, 3.5 m lanes. Right-hand traffic,
so the eastbound (+x) lane has its centerline at y = −1.75 and the westbound one at y = +1.75.
An intersection box covers x ∈ [80, 120]. The ego sits in the eastbound lane at the origin,
heading east at 10 m/s, with a 2-s constant-speed history; the expert drives on at 10 m/s.
"""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import metrics as M  # noqa: E402

T = np.arange(1, 9) * 0.5                 # plan times 0.5 … 4 s
FRONT = M.REAR_AXLE_TO_CENTER + M.EGO_LENGTH / 2   # rear axle → front bumper, 4.049 m
REAR = M.EGO_LENGTH / 2 - M.REAR_AXLE_TO_CENTER    # rear axle → rear bumper, 1.127 m


def rect(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def straight(v, y=None):
    """Constant speed v along the ego's x axis, optional lateral offsets y (8,)."""
    plan = np.zeros((8, 3))
    plan[:, 0] = v * T
    if y is not None:
        plan[:, 1] = y
    return plan


def scene(ego_pose=(0.0, -1.75, 0.0), agents=(), static=(), stops=(), red=None, expert=None):
    """agents: list of (41, 5) box tracks with constant speeds: [(track, speed), ...]."""
    xs = np.arange(-60.0, 161.0)
    east = np.column_stack([xs, np.full_like(xs, -1.75)])
    west = np.column_stack([xs[::-1], np.full_like(xs, 1.75)])
    n_ag = len(agents)
    boxes = np.zeros((41, n_ag, 5))
    speeds = np.zeros((41, n_ag))
    for i, (track, v) in enumerate(agents):
        boxes[:, i], speeds[:, i] = track, v
    hist_x = 10.0 * 0.1 * np.arange(-19, 1)                        # 20 states at 10 m/s, last = 0
    return M.ScoringScene(
        ego_pose=np.array(ego_pose, float), ego_speed=10.0,
        history=np.column_stack([hist_x, np.zeros(20), np.zeros(20)]),
        lanes=[east, west], lane_in_intersection=np.array([False, False]), lane_width=3.5,
        drivable=[rect(-60, 160, -3.5, 3.5)], intersections=[rect(80, 120, -3.5, 3.5)],
        stop_areas=list(stops),
        stop_red=np.zeros((41, len(stops)), bool) if red is None else np.asarray(red),
        agents=boxes, agent_valid=np.ones((41, n_ag), bool), agent_speed=speeds,
        static=np.array(static, float).reshape(-1, 5), route=east[60:],
        expert=straight(10.0) if expert is None else expert)


def track(x0, y0, vx, vy, heading=0.0, length=5.0, width=2.0):
    t = np.arange(41) * 0.1
    return np.column_stack([x0 + vx * t, y0 + vy * t, np.full(41, heading),
                            np.full(41, length), np.full(41, width)])


# ----------------------------------------------------------------------------- geometry
def test_geometry_primitives():
    states = M.interpolate_plan(straight(10.0))
    assert states.shape == (41, 3) and np.allclose(states[:, 0], np.arange(41))
    # headings interpolate through ±π without spinning the long way round
    turn = np.zeros((8, 3)); turn[:, 2] = np.where(T <= 0.5, 3.0, -3.0)
    assert np.abs(np.diff(M.interpolate_plan(turn, (0, 0, 3.0))[:, 2])).max() < 0.1
    w = M.to_world(np.array([[1.0, 0.0, 0.0]]), np.array([5.0, 5.0, np.pi / 2]))
    assert np.allclose(w, [[5.0, 6.0, np.pi / 2]])
    c = M.ego_corners(np.zeros((1, 3)))[0]
    assert np.allclose(c[0], [FRONT, M.EGO_WIDTH / 2])            # front-left corner
    assert np.allclose(c[2], [-REAR, -M.EGO_WIDTH / 2])           # rear-right corner
    # SAT: a 45°-rotated unit square (half-diagonal √2) touches the square [-1, 1]² by its tip
    # while its center is closer than 1 + √2 = 2.414
    sq = M.box_corners(np.array([0.0, 0.0, 0.0, 2.0, 2.0]))
    diamond = lambda x: M.box_corners(np.array([x, 0.0, np.pi / 4, 2.0, 2.0]))
    assert M.polygons_overlap(sq, diamond(2.3)) and not M.polygons_overlap(sq, diamond(2.5))
    L = np.array([[0, 0], [4, 0], [4, 4], [3, 4], [3, 1], [0, 1]], float)   # non-convex L shape
    inside = M.points_in_polygon(np.array([[3.5, 3.0], [1.0, 3.0], [1.0, 0.5]]), L)
    assert inside.tolist() == [True, False, True]
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    d, arc = M.project_to_polyline(np.array([[5.0, 2.0], [12.0, 4.0]]), line)
    assert np.allclose(d, [2.0, 2.0]) and np.allclose(arc, [5.0, 14.0])


def test_box_sat_agrees_with_polygon_sat_and_sampling():
    rng = np.random.default_rng(0)
    b1 = np.column_stack([rng.uniform(-4, 4, (500, 2)), rng.uniform(-np.pi, np.pi, 500),
                          rng.uniform(0.5, 5, (500, 2))])
    b2 = b1[rng.permutation(500)]
    fast = M.boxes_overlap(b1, b2)
    assert (fast == M.polygons_overlap(M.box_corners(b1), M.box_corners(b2))).all()
    assert 0.2 < fast.mean() < 0.8                                 # both outcomes are exercised
    # independent reference: a dense grid of points of box 1 found inside box 2 proves overlap
    u = np.linspace(-0.5, 0.5, 41)
    g = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)            # unit-box grid, (41², 2)
    for i in range(100):
        x, y, th, l, w = b1[i]
        local = g * [l, w]
        pts = np.column_stack([x + np.cos(th) * local[:, 0] - np.sin(th) * local[:, 1],
                               y + np.sin(th) * local[:, 0] + np.cos(th) * local[:, 1]])
        if M.points_in_polygon(pts, M.box_corners(b2[i])).any():
            assert fast[i]


def test_savgol_derivatives_are_exact_on_polynomials():
    t = np.arange(30) * M.DT
    d1 = M._savgol_matrix(30, M.SG_WINDOW, 2, 1) / M.DT
    d2 = M._savgol_matrix(30, M.SG_WINDOW, 3, 2) / M.DT ** 2
    assert np.allclose(d1 @ (3 * t ** 2 - t), 6 * t - 1)          # ends included
    assert np.allclose(d2 @ t ** 3, 6 * t)


def test_bad_and_empty_scenes():
    s = scene()
    s.agents = np.zeros((40, 2, 5))                                # 40 states instead of 41
    with pytest.raises(AssertionError, match="agents"):
        M.score_scene(straight(10.0), s)
    empty = M.ScoringScene(
        ego_pose=np.zeros(3), ego_speed=0.0, history=np.zeros((1, 3)), lanes=[],
        lane_in_intersection=np.zeros(0, bool), lane_width=3.5, drivable=[], intersections=[],
        stop_areas=[], stop_red=np.zeros((41, 0), bool), agents=np.zeros((41, 0, 5)),
        agent_valid=np.zeros((41, 0), bool), agent_speed=np.zeros((41, 0)), static=[],
        route=np.zeros((0, 2)), expert=straight(10.0))
    raw = M.sub_metrics(straight(10.0), empty)
    assert (raw["nc"], raw["ttc"], raw["tlc"], raw["ep"]) == (1.0, 1.0, 1.0, 1.0)
    assert (raw["dac"], raw["ddc"]) == (0.0, 0.0)                 # no road, no lanes
    r = M.score_scene(straight(10.0), empty)                       # the expert fails DAC, DDC too
    assert r["dac"] == 1.0 and r["ddc"] == 1.0


# ----------------------------------------------------------------------------- safety
def test_nc_front_hit_of_stopped_car_is_at_fault():
    s = scene(agents=[(track(FRONT + 10 + 2.5, -1.75, 0, 0), 0.0)])
    assert M.no_collision(straight(10.0), s) == 0.0
    assert M.no_collision(np.zeros((8, 3)), s) == 1.0              # stopped ego: never hits it


def test_nc_rear_end_by_other_car_is_not_at_fault():
    s = scene(agents=[(track(-REAR - 5 - 2.5, -1.75, 15.0, 0), 15.0)])   # closes at 10 m/s
    assert M.no_collision(straight(5.0), s) == 1.0
    # still not at fault while straddling lanes: the rear rule comes before the lateral one
    y = -0.6
    s_straddle = scene(ego_pose=(0, y, 0), agents=[(track(-REAR - 5 - 2.5, y, 15.0, 0), 15.0)])
    assert M.no_collision(straight(5.0), s_straddle) == 1.0
    assert M.time_to_collision(straight(5.0), s) == 1.0           # it is behind, not ahead


def test_nc_lateral_only_at_fault_when_straddling():
    # a car coming down from the north into the ego's left side, in the middle of its body
    agent = (track(2.461, 4.0, 0.0, -3.0, heading=-np.pi / 2), 3.0)
    assert M.no_collision(straight(1.0), scene(agents=[agent])) == 1.0
    assert M.no_collision(straight(1.0), scene(ego_pose=(0, -0.6, 0), agents=[agent])) == 0.0


def test_nc_static_box_gives_half():
    assert M.no_collision(straight(10.0), scene(static=[[16.5, -1.75, 0, 1, 1]])) == 0.5


def test_dac():
    assert M.drivable_area(straight(10.0), scene()) == 1.0
    assert M.drivable_area(straight(10.0, y=-5 * T / 4), scene()) == 0.0


def test_tlc_red_green_and_other_approach():
    east_stop, west_stop = rect(30, 32, -3.5, 0), rect(30, 32, 0, 3.5)
    always = np.ones((41, 1), bool)
    assert M.traffic_light(straight(10.0), scene(stops=[east_stop], red=always)) == 0.0
    assert M.traffic_light(straight(10.0), scene(stops=[east_stop], red=~always)) == 1.0
    assert M.traffic_light(straight(10.0), scene(stops=[west_stop], red=always)) == 1.0
    # red for the first second only: the ego's front reaches x = 30 at about 2.6 s
    early = np.arange(41)[:, None] <= 10
    assert M.traffic_light(straight(10.0), scene(stops=[east_stop], red=early)) == 1.0


def test_ddc_brackets_and_intersection_skip():
    oncoming = scene(ego_pose=(0.0, 1.75, 0.0))                     # heading east in the west lane
    assert M.driving_direction(straight(10.0), scene()) == 1.0
    assert M.driving_direction(straight(3.5), oncoming) == 0.5     # 3.5 m per 1-s window
    assert M.driving_direction(straight(1.5), oncoming) == 1.0     # 1.5 m per window
    assert M.driving_direction(straight(8.0), oncoming) == 0.0     # 8 m per window
    in_box = scene(ego_pose=(81.5, 1.75, 0.0))                      # inside the intersection
    assert M.driving_direction(straight(8.0), in_box) == 1.0


def test_lk_drift_duration():
    s = scene(ego_pose=(0.0, -1.75 + 0.7, 0.0))                     # 0.7 m left of the centerline
    back_after = lambda t_hold: straight(10.0, y=np.where(T <= t_hold, 0.0, -0.7))
    assert M.lane_keeping(back_after(2.5), s) == 0.0               # off for 2.6 s
    assert M.lane_keeping(back_after(1.5), s) == 1.0               # off for 1.6 s
    assert M.lane_keeping(straight(10.0), scene()) == 1.0


def test_ttc_closing_on_car_ahead():
    for gap, expected in [(2.0, 0.0), (12.0, 1.0)]:                # gap left after 4 s at 10 m/s
        s = scene(agents=[(track(40 + FRONT + gap + 2.5, -1.75, 0, 0), 0.0)])
        assert M.no_collision(straight(10.0), s) == 1.0            # never touched
        assert M.time_to_collision(straight(10.0), s) == expected


# ----------------------------------------------------------------------------- quality
def test_ep_against_hand_values():
    s = scene()                                                     # expert: 40 m of progress
    assert M.ego_progress(straight(5.0), s) == pytest.approx(0.5)   # 20 / 40
    assert M.ego_progress(straight(3.0, y=0.5), s) == pytest.approx(12 / 40)
    assert M.ego_progress(straight(15.0), s) == 1.0                # clipped
    assert M.ego_progress(np.zeros((8, 3)), scene(expert=straight(1.0))) == 1.0  # expert < 5 m


def test_hc_smooth_vs_jerky():
    s = scene()
    assert M.history_comfort(straight(10.0), s) == 1.0
    brake = np.zeros((8, 3)); brake[:, 0] = 10 * T - 0.75 * T ** 2  # −1.5 m/s², comfortable
    assert M.history_comfort(brake, s) == 1.0
    jerky = np.zeros((8, 3)); jerky[:, 0] = np.cumsum(np.tile([6.0, 2.0], 4))  # 12, 4, 12 … m/s
    assert M.history_comfort(jerky, s) == 0.0
    yaw = np.zeros((8, 3)); yaw[:, 0] = 10 * T; yaw[:, 2] = np.where(np.arange(8) % 2, 0.3, 0.0)
    assert M.history_comfort(yaw, s) == 0.0                        # wagging heading


def test_ec_consistent_inconsistent_missing():
    now = scene()
    prev = scene(ego_pose=(-5.0, -1.75, 0.0))                       # 0.5 s earlier at 10 m/s
    assert M.extended_comfort(straight(10.0), now, straight(10.0), prev) == 1.0
    # one world trajectory, braking at 3 m/s² from τ = 2 s (τ: time since the previous scene),
    # planned from both scenes: consistent, and only if the 0.5 s shift is applied
    x = lambda tau: 10 * tau - 1.5 * np.clip(tau - 2, 0, None) ** 2
    before, after = np.zeros((8, 3)), np.zeros((8, 3))
    before[:, 0], after[:, 0] = x(T), x(0.5 + T) - x(0.5)
    assert M.extended_comfort(after, now, before, prev) == 1.0
    assert M.extended_comfort(after, now, before, now) == 1.0      # rigid-motion invariant
    assert M.extended_comfort(after, now, after, prev) == 0.0      # = ignoring the 0.5 s shift
    stop = np.zeros((8, 3)); stop[:, 0] = np.minimum(10 * T - 2.5 * T ** 2, 10.0)  # 10 → 0 in 2 s
    assert M.extended_comfort(straight(10.0), now, stop, prev) == 0.0
    assert M.score_scene(straight(10.0), now)["ec"] is None
    assert M.score_scene(straight(10.0), now, straight(10.0), prev)["ec"] == 1.0


# ----------------------------------------------------------------------------- filter and scores
def test_human_filter():
    off = straight(10.0, y=-5 * T / 4)                              # drives off the road
    s = scene(expert=off)
    assert M.sub_metrics(off, s)["dac"] == 0.0
    assert M.score_scene(off, s)["dac"] == 1.0
    assert M.score_scene(off, scene())["dac"] == 0.0               # a good expert: no filter


def test_epdms_arithmetic():
    m = dict(nc=1.0, dac=1.0, ddc=0.5, tlc=1.0, ep=0.5, ttc=1.0, lk=1.0, hc=0.0, ec=None)
    e, d = M.epdms_scores(m)
    assert d == pytest.approx(9.5 / 14) and e == pytest.approx(0.5 * 9.5 / 14)
    e, d = M.epdms_scores({**m, "ec": 1.0})
    assert d == pytest.approx(11.5 / 16) and e == pytest.approx(0.5 * 11.5 / 16)
    # end to end: 3.5 m/s in the oncoming lane after a 10 m/s history; the expert drives on at
    # 10 m/s in that same lane, so it fails DDC and LK itself and both are filtered to 1
    s = scene(ego_pose=(0.0, 1.75, 0.0))
    raw = M.sub_metrics(straight(3.5), s)
    assert (raw["ddc"], raw["lk"], raw["hc"]) == (0.5, 0.0, 0.0)  # HC: 10 → 3.5 m/s at once
    r = M.score_scene(straight(3.5), s)
    assert (r["ddc"], r["lk"], r["hc"]) == (1.0, 1.0, 0.0)
    assert (r["nc"], r["dac"], r["tlc"], r["ttc"]) == (1.0, 1.0, 1.0, 1.0)
    assert r["ep"] == pytest.approx(0.35)                          # 14 m / 40 m along the route
    assert r["epdms_dagger"] == pytest.approx((5 * 0.35 + 5 + 2) / 14)
    assert r["epdms"] == pytest.approx(r["epdms_dagger"])
    agg = M.aggregate([r, {**r, "ep": 1.0, "ec": 1.0}])
    assert agg["ep"] == pytest.approx(67.5) and agg["ec"] == pytest.approx(100.0)
    assert agg["epdms"] == pytest.approx(100 * r["epdms"])


def test_displacement_errors():
    gt = straight(10.0)
    plan = gt.copy(); plan[-1] = [37.0, 4.0, np.deg2rad(350.0)]    # final gt pose: [40, 0, 0]
    e = M.displacement_errors(plan, gt)
    assert e["fde"] == pytest.approx(5.0) and e["dx"] == pytest.approx(3.0)
    assert e["dy"] == pytest.approx(4.0) and e["dtheta_deg"] == pytest.approx(10.0)
    e = M.displacement_errors(np.stack([plan, gt]), np.stack([gt, gt]))
    assert e["fde"] == pytest.approx(2.5)


def test_hit_rate_ranks_and_ties():
    costs = np.array([[0.1, 0.5, 0.9, 0.3],     # GT (col 0) cheapest → rank 1
                      [0.5, 0.4, 0.9, 0.3],     # two cheaper → rank 3
                      [0.4, 0.4, 0.9, 0.9],     # a tie → rank 2 (pessimistic)
                      [0.9, 0.1, 0.2, 0.3]])    # worst → rank 4
    h = M.hit_rate(costs, 0, ks=(1, 2, 3))
    assert h == {"hit@1": 25.0, "hit@2": 50.0, "hit@3": 75.0}
    assert M.hit_rate(costs, np.array([3, 3, 3, 3]), ks=(1,))["hit@1"] == 25.0
