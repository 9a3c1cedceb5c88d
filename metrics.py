"""EPDMS-style scoring of a planned trajectory in the toy driving world, modeled on NAVSIM v2.

The toy world knows its map, lanes, agents and lights exactly, so a plan can be scored the way
NAVSIM v2 scores one on real logs: four multiplicative safety sub-metrics (NC, DAC, DDC, TLC)
times a weighted average of driving-quality sub-metrics (EP, TTC, LK, HC, EC). This file holds
the geometry, every sub-metric, the human filter, EPDMS (Eq. 25) and EPDMS† (Eq. 26), the
final-pose errors (FDE, Δx, Δy, Δθ; Appendix "Metrics") and the hit rate (Eqs. 27-28).

    from metrics import ScoringScene, score_scene, aggregate
    m = score_scene(plan, scene, prev_plan, prev_scene)  # plan: (8, 3) poses in the ego frame
    print(aggregate([m1, m2, ...]))                      # per-key means in percent
    python -m pytest -q tests/test_metrics.py            # hand-built scenes with known scores

Simplifications relative to NAVSIM v2 (all of them):
- No tracking. NAVSIM has an LQR controller drive a kinematic bicycle model along the plan and
  scores the simulated states; we score the 10 Hz linear interpolation of the plan directly.
- Agents replay their logged boxes (non-reactive, as in NAVSIM stage 1). Only vehicles and
  static boxes exist: no pedestrians or cyclists.
- NC's at-fault rules, decided at the first contact with each object (later contacts with it are
  ignored, as in NAVSIM): ego stopped (|v| < STOP_SPEED) → not at fault; agent stopped → at
  fault; the agent touches the ego's front bumper → at fault; it touches the rear bumper while
  closing in → not at fault; anything else is lateral, at fault only when a footprint corner is
  off-road or the ego straddles lanes: its center lies more than (lane_width − EGO_WIDTH)/2 from
  every lane centerline, i.e. the body sticks out of the nearest lane (NAVSIM: lane polygons).
- Lanes are centerlines with one width: "in a lane" = within lane_width/2 of its centerline, "of
  the ego's direction" = the local segment points within 90° of the ego heading.
- TTC ignores static boxes (NC and DAC cover them) and agents the ego has already touched; its
  speed is the plan's own finite-difference speed; "ahead" is judged at the current state.
- TLC: each stop area has its own red/green signal per state (no lane-connector graph), and
  touching any red stop area counts, whatever the ego's heading. Stop areas must be convex; the
  footprint test is then an exact separating-axis test.
- EP's reference is the logged expert, not the PDM-Closed planner, and it is not safety-checked.
- Comfort uses our own Savitzky–Golay derivatives over a short window (SG_WINDOW = 0.8 s, order 2;
  order 3 for the yaw acceleration), chained position → velocity → acceleration → jerk; NAVSIM
  fits one polynomial over the whole horizon of tracked (already smooth) states. A window that
  long would erase the oscillations HC exists to catch in untracked plans.
- EC differentiates both plans' 10 Hz interpolations over their full length, then compares the
  36 shared states t … t+3.5 s. The previous scene is taken to be exactly 0.5 s earlier, in the
  same world frame.
- Human filter: a plan's sub-metric is set to 1 where the expert scores exactly 0 (so NC = 0.5
  from a static hit is not filtered).
"""
from dataclasses import dataclass
from functools import lru_cache
from math import factorial

import numpy as np

# ----------------------------------------------------------------------------- constants
EGO_LENGTH = 5.176           # m, nuPlan's car (Chrysler Pacifica), as in NAVSIM
EGO_WIDTH = 2.297            # m
REAR_AXLE_TO_CENTER = 1.461  # m, the box center lies this far ahead of the rear axle (the pose)
DT = 0.1                     # s, scoring resolution (10 Hz)
N_STATES = 41                # 0 … 4 s at 10 Hz, the current state included
PLAN_DT = 0.5                # s, spacing of the 8 planned poses
STOP_SPEED = 0.1             # m/s, below this the ego / an agent counts as stopped (NC, TTC)
TTC_STEPS = (3, 6, 9)        # TTC look-ahead in 10 Hz states: 0.3, 0.6, 0.9 s
DDC_WINDOW = 10              # intervals (1 s) over which wrong-way distance is summed
DDC_BRACKETS = (2.0, 6.0)    # m: < 2 → 1, < 6 → 0.5, else 0
LK_MAX_OFFSET = 0.5          # m from the own-direction centerline …
LK_STEPS = 20                # … for this many consecutive 10 Hz intervals (2 s) → LK = 0
EP_MIN_PROGRESS = 5.0        # m; an expert progressing less than this gives EP = 1
SG_WINDOW = 9                # samples (0.8 s) of the Savitzky–Golay derivative filters
LON_ACC_BOUNDS = (-4.05, 2.40)  # m/s², nuPlan comfort bounds (open intervals) used by HC
MAX_LAT_ACC = 4.89              # m/s²
MAX_JERK = 8.37                 # m/s³, the derivative of the acceleration magnitude
MAX_LON_JERK = 4.13             # m/s³
MAX_YAW_ACC = 1.93              # rad/s²
MAX_YAW_RATE = 0.95             # rad/s
EC_BOUNDS = {"acc": 0.7, "jerk": 0.5, "yaw_rate": 0.1, "yaw_acc": 0.1}  # RMS differences, NAVSIM v2
KEYS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")


@dataclass(eq=False)  # eq=False: scenes compare by identity and can carry a cache (prepare)
class ScoringScene:
    ego_pose: np.ndarray        # (3,) world pose of the ego (rear axle) at the current time t
    ego_speed: float            # m/s at t (the logged speed)
    history: np.ndarray         # (Hh, 3) the ego's logged past poses at 10 Hz in the CURRENT ego frame, oldest first, last row = [0,0,0] (for HC)
    lanes: list                 # list of (n_i, 2) float arrays: lane centerlines, world frame, point order = driving direction
    lane_in_intersection: np.ndarray  # (n_lanes,) bool: connector lanes inside intersections
    lane_width: float           # m, lane width (all lanes)
    drivable: list              # list of (n_i, 2) polygons (world frame) whose union is the drivable area (roads + intersections)
    intersections: list         # list of (n_i, 2) polygons
    stop_areas: list            # list of (n_i, 2) polygons: a strip across one approach's lanes at its stop line
    stop_red: np.ndarray        # (41, n_stop) bool: that approach's light is red at each of the 41 states (0..4 s, 10 Hz)
    agents: np.ndarray          # (41, n_agents, 5) other vehicles' boxes [x_center, y_center, θ, length, width], world frame
    agent_valid: np.ndarray     # (41, n_agents) bool
    agent_speed: np.ndarray     # (41, n_agents) m/s along their heading
    static: np.ndarray          # (n_static, 5) static obstacles' boxes (buildings, poles, trees trunks) [x, y, θ, length, width]
    route: np.ndarray           # (n, 2) polyline of the ego's route centerline ahead (world frame), for EP progress
    expert: np.ndarray          # (8, 3) the logged human future in the current ego frame (EP reference, human filter)


# ----------------------------------------------------------------------------- poses and boxes
def interpolate_plan(plan, current=(0.0, 0.0, 0.0)):
    """(8, 3) poses at t = 0.5 … 4 s → (41, 3) states at t = 0, 0.1, … 4 s, the current pose
    first; x, y and the unwrapped heading linearly (headings are left unwrapped)."""
    plan = np.asarray(plan, dtype=np.float64)
    assert plan.shape == (8, 3) and np.isfinite(plan).all(), \
        f"a plan is 8 finite poses [x, y, θ] 0.5 s apart, got shape {plan.shape}; reshape to (8, 3)"
    knots = np.concatenate([np.asarray(current, np.float64)[None], plan])     # (9, 3)
    knots[:, 2] = np.unwrap(knots[:, 2])
    t_knots, t = np.arange(9) * PLAN_DT, np.arange(N_STATES) * DT
    return np.stack([np.interp(t, t_knots, knots[:, j]) for j in range(3)], -1)  # (41, 3)


def to_world(poses, ego_pose):
    """Poses (..., 3) in the frame of ego_pose (3,) → world frame: rotate, translate, add θ."""
    poses = np.asarray(poses, np.float64)
    x0, y0, th0 = np.asarray(ego_pose, np.float64)
    c, s = np.cos(th0), np.sin(th0)
    x, y = poses[..., 0], poses[..., 1]
    return np.stack([x0 + c * x - s * y, y0 + s * x + c * y, poses[..., 2] + th0], -1)


def plan_states(plan, scene):
    """(8, 3) ego-frame plan → the (41, 3) world-frame rear-axle states every sub-metric scores."""
    return to_world(interpolate_plan(plan), scene.ego_pose)


def box_corners(boxes):
    """Boxes (..., 5) [x_c, y_c, θ, length, width] → corners (..., 4, 2), ordered front-left,
    front-right, rear-right, rear-left: [0:2] is the front bumper, [2:4] the rear one."""
    boxes = np.asarray(boxes, np.float64)
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float64) * 0.5  # (4, 2)
    local = signs * boxes[..., None, 3:5]                                       # (..., 4, 2)
    c, s = np.cos(boxes[..., 2:3]), np.sin(boxes[..., 2:3])                     # (..., 1)
    x = boxes[..., 0:1] + c * local[..., 0] - s * local[..., 1]
    y = boxes[..., 1:2] + s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], -1)


def ego_boxes(poses):
    """Rear-axle poses (T, 3) → ego boxes (T, 5), the center REAR_AXLE_TO_CENTER ahead."""
    poses = np.asarray(poses, np.float64)
    boxes = np.empty((len(poses), 5))
    boxes[:, 0] = poses[:, 0] + REAR_AXLE_TO_CENTER * np.cos(poses[:, 2])
    boxes[:, 1] = poses[:, 1] + REAR_AXLE_TO_CENTER * np.sin(poses[:, 2])
    boxes[:, 2], boxes[:, 3], boxes[:, 4] = poses[:, 2], EGO_LENGTH, EGO_WIDTH
    return boxes


def ego_corners(poses):
    """Rear-axle poses (T, 3) → footprint corners (T, 4, 2)."""
    return box_corners(ego_boxes(poses))


# ----------------------------------------------------------------------------- geometry
def polygons_overlap(p, q):
    """Separating axis theorem for convex polygons p (..., m, 2), q (..., n, 2), batch dims
    broadcast → (...) bool. Two convex shapes are disjoint iff their projections onto some edge
    normal of either one are disjoint. A 2-point polygon is a segment (a bumper). Touching
    counts as no overlap; zero-length edges give no axis."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    batch = np.broadcast_shapes(p.shape[:-2], q.shape[:-2])
    p, q = np.broadcast_to(p, batch + p.shape[-2:]), np.broadcast_to(q, batch + q.shape[-2:])
    edges = np.concatenate([np.roll(p, -1, -2) - p, np.roll(q, -1, -2) - q], -2)  # (..., m+n, 2)
    axes = np.stack([-edges[..., 1], edges[..., 0]], -1)                          # edge normals
    proj_p = np.einsum("...ki,...vi->...kv", axes, p)                             # (..., m+n, m)
    proj_q = np.einsum("...ki,...vi->...kv", axes, q)                             # (..., m+n, n)
    apart = (proj_p.max(-1) <= proj_q.min(-1)) | (proj_q.max(-1) <= proj_p.min(-1))
    return ~(apart & ((axes ** 2).sum(-1) > 1e-18)).any(-1)


def boxes_overlap(b1, b2):
    """Oriented boxes b1, b2 (..., 5) [x, y, θ, length, width], broadcast → (...) bool: the SAT
    specialised to rectangles. The axes are the boxes' own directions u_i, n_i; box j reaches
    (l_j/2)|a·u_j| + (w_j/2)|a·n_j| along a unit axis a, which with c, s = |cos|, |sin| of
    θ2 − θ1 is closed form, so no corners are built. Touching counts as no overlap."""
    b1, b2 = np.asarray(b1, np.float64), np.asarray(b2, np.float64)
    dx, dy = b2[..., 0] - b1[..., 0], b2[..., 1] - b1[..., 1]         # center offset
    l1, w1, l2, w2 = b1[..., 3] / 2, b1[..., 4] / 2, b2[..., 3] / 2, b2[..., 4] / 2
    c1, s1, c2, s2 = np.cos(b1[..., 2]), np.sin(b1[..., 2]), np.cos(b2[..., 2]), np.sin(b2[..., 2])
    c, s = np.abs(c1 * c2 + s1 * s2), np.abs(c1 * s2 - s1 * c2)
    apart = np.abs(dx * c1 + dy * s1) >= l1 + l2 * c + w2 * s           # along u1
    apart |= np.abs(-dx * s1 + dy * c1) >= w1 + l2 * s + w2 * c         # along n1
    apart |= np.abs(dx * c2 + dy * s2) >= l2 + l1 * c + w1 * s          # along u2
    apart |= np.abs(-dx * s2 + dy * c2) >= w2 + l1 * s + w1 * c         # along n2
    return ~apart


def points_in_polygon(points, poly):
    """Even-odd ray casting, points (N, 2) in a simple polygon (M, 2) → (N,) bool: a ray to +x
    from a point crosses the boundary an odd number of times iff the point is inside."""
    x, y = points[:, 0:1], points[:, 1:2]                      # (N, 1)
    x0, y0 = poly[:, 0], poly[:, 1]                            # (M,)
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    spans = (y0 > y) != (y1 > y)                               # (N, M): the edge spans the ray's y
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return ((spans & (x < x_cross)).sum(1) % 2) == 1


def points_in_any(points, polys):
    """points (N, 2) in the union of polys (prepare's list of (lo, hi, polygon)) → (N,) bool."""
    inside = np.zeros(len(points), bool)
    for lo, hi, poly in polys:
        cand = ~inside & np.all((points >= lo) & (points <= hi), 1)  # bounding-box pre-filter
        if cand.any():
            inside[cand] = points_in_polygon(points[cand], poly)
    return inside


def segment_distances(points, a, b):
    """Distances of points (N, 2) to segments a→b (S, 2) → d (N, S), and the clamped position
    t ∈ [0, 1] of the closest point along each segment (N, S)."""
    ab = b - a                                                               # (S, 2)
    ap = points[:, None, :] - a[None]                                        # (N, S, 2)
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(ap - t[..., None] * ab, axis=-1), t


def project_to_polyline(points, line):
    """points (N, 2) onto a polyline (n ≥ 2, 2) → distance (N,) and arc length (N,) of the
    nearest polyline point."""
    seg_len = np.linalg.norm(np.diff(line, axis=0), axis=1)                  # (n-1,)
    start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])                 # arc at segment starts
    d, t = segment_distances(points, line[:-1], line[1:])                    # (N, n-1)
    j, rows = d.argmin(1), np.arange(len(points))
    return d[rows, j], start[j] + t[rows, j] * seg_len[j]


# ----------------------------------------------------------------------------- scene preparation
def _array(x, shape, name, dtype=np.float64):
    """np.asarray(x) checked against shape (None = any size); empty input → empty of that shape."""
    a = np.asarray(x, dtype)
    if a.size == 0:
        return np.zeros([n or 0 for n in shape], dtype)
    ok = a.ndim == len(shape) and all(n is None or n == m for n, m in zip(shape, a.shape))
    want = "(" + ", ".join("n" if n is None else str(n) for n in shape) + ")"
    assert ok, f"scene.{name} must have shape {want}, got {a.shape}; see the ScoringScene comments"
    return a


def _polygons(polys, name, convex=False):
    out = []
    for i, p in enumerate(polys):
        p = _array(p, (None, 2), f"{name}[{i}]")
        if len(p) > 1 and np.allclose(p[0], p[-1]):
            p = p[:-1]                               # a closed ring repeats its first vertex
        assert len(p) >= 3, f"scene.{name}[{i}] has {len(p)} vertices; a polygon needs 3 or more"
        if convex:
            e = np.roll(p, -1, 0) - p
            turn = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
            assert (turn >= -1e-9).all() or (turn <= 1e-9).all(), \
                f"scene.{name}[{i}] is not convex; split it into convex pieces (TLC uses SAT)"
        out.append((p.min(0), p.max(0), p))
    return out


def prepare(scene):
    """Validate a scene and precompute its lane-segment arrays and polygon boxes, once: they are
    cached on the scene (scene._prep), so do not edit a scene after it has been scored."""
    prep = getattr(scene, "_prep", None)
    if prep is not None:
        return prep
    agents = _array(scene.agents, (N_STATES, None, 5), "agents")             # (41, A, 5)
    A = agents.shape[1]
    conn = _array(scene.lane_in_intersection, (len(scene.lanes),), "lane_in_intersection", bool)
    history = _array(scene.history, (None, 3), "history")
    assert len(history) == 0 or np.abs(history[-1, :2]).max() < 1e-2, \
        "scene.history's last row must be the current pose [0, 0, 0] (CURRENT ego frame)"
    # all lanes' segments flattened: endpoints, unit directions, connector flags, bounding boxes
    seg_a, seg_b, seg_conn = [np.zeros((0, 2))], [np.zeros((0, 2))], [np.zeros(0, bool)]
    for i, lane in enumerate(scene.lanes):
        lane = _array(lane, (None, 2), f"lanes[{i}]")
        seg_a.append(lane[:-1]), seg_b.append(lane[1:])
        seg_conn.append(np.full(len(lane[1:]), conn[i]))
    seg_a, seg_b, seg_conn = np.concatenate(seg_a), np.concatenate(seg_b), np.concatenate(seg_conn)
    seg_len = np.linalg.norm(seg_b - seg_a, axis=1, keepdims=True)
    route = _array(scene.route, (None, 2), "route")
    prep = dict(
        agents=agents, valid=_array(scene.agent_valid, (N_STATES, A), "agent_valid", bool),
        speed=_array(scene.agent_speed, (N_STATES, A), "agent_speed"),
        static=_array(scene.static, (None, 5), "static"), history=history,
        stop_red=_array(scene.stop_red, (N_STATES, len(scene.stop_areas)), "stop_red", bool),
        route=route if len(route) >= 2 else None,
        seg_a=seg_a, seg_b=seg_b, seg_u=(seg_b - seg_a) / np.maximum(seg_len, 1e-9),
        seg_conn=seg_conn, seg_lo=np.minimum(seg_a, seg_b), seg_hi=np.maximum(seg_a, seg_b),
        drivable=_polygons(scene.drivable, "drivable"),
        intersections=_polygons(scene.intersections, "intersections"),
        stops=[p for _, _, p in _polygons(scene.stop_areas, "stop_areas", convex=True)])
    prep["expert_progress"] = _route_progress(plan_states(scene.expert, scene), prep)
    scene._prep = prep
    return prep


def _lane_distance(points, headings, scene, own_direction=True, road_only=False):
    """Distance (T,) from each point to the nearest lane centerline: with own_direction only
    segments pointing within 90° of the heading count, with road_only no connector lanes.
    Exact up to lane_width; segments farther away are pre-filtered and may read as inf."""
    P = prepare(scene)
    lo, hi = points.min(0) - scene.lane_width, points.max(0) + scene.lane_width
    s_lo, s_hi = P["seg_lo"], P["seg_hi"]
    near = (s_hi[:, 0] >= lo[0]) & (s_hi[:, 1] >= lo[1])                     # bounding boxes meet
    near &= (s_lo[:, 0] <= hi[0]) & (s_lo[:, 1] <= hi[1])
    if road_only:
        near &= ~P["seg_conn"]
    idx = np.flatnonzero(near)
    if idx.size == 0:
        return np.full(len(points), np.inf)
    d, _ = segment_distances(points, P["seg_a"][idx], P["seg_b"][idx])       # (T, S')
    if own_direction:
        heading = np.stack([np.cos(headings), np.sin(headings)], -1)        # (T, 2)
        d = np.where(heading @ P["seg_u"][idx].T > 0, d, np.inf)
    return d.min(1)


def _route_progress(states, P):
    """Arc length gained along the route from the first state to the last (rear axles)."""
    if P["route"] is None:
        return 0.0
    _, arc = project_to_polyline(states[[0, -1], :2], P["route"])
    return float(arc[1] - arc[0])


def _lon_speed(states):
    """Signed speed along the heading (T,), from central differences of the rear-axle path."""
    v = np.gradient(states[:, :2], DT, axis=0)                               # (T, 2)
    return v[:, 0] * np.cos(states[:, 2]) + v[:, 1] * np.sin(states[:, 2])


def _longest_run(mask):
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best


# ----------------------------------------------------------------------------- safety sub-metrics
def no_collision(plan, scene):
    """NC: 0 after an at-fault collision with a vehicle, 0.5 with a static box, else 1 (the
    minimum over the 41 states), judged at each object's first contact. At fault: the ego moving
    into a stopped agent, an agent on the ego's front bumper, a lateral contact while the ego is
    off-road or straddling lanes. Not at fault: the ego stopped, a closing agent on the rear
    bumper, a lateral contact in lane. (NAVSIM: same rule order, on lane polygons.)"""
    P, states = prepare(scene), plan_states(plan, scene)
    boxes, ego = ego_boxes(states), ego_corners(states)                      # (41, 5), (41, 4, 2)
    v = _lon_speed(states)
    moving = np.abs(v) >= STOP_SPEED
    score = 1.0
    if len(P["static"]):
        hit = boxes_overlap(boxes[:, None], P["static"][None])                # (41, n_static)
        if moving[hit.argmax(0)[hit.any(0)]].any():                          # at first contacts
            score = 0.5
    hit = boxes_overlap(boxes[:, None], P["agents"]) & P["valid"]             # (41, A)
    for a in np.flatnonzero(hit.any(0)):
        k = hit[:, a].argmax()                                               # first contact
        if not moving[k]:
            continue                                                         # ego stopped
        box = box_corners(P["agents"][k, a])                                 # (4, 2)
        if P["speed"][k, a] < STOP_SPEED or polygons_overlap(ego[k, 0:2], box):
            return 0.0                                                       # stopped agent / front
        th, th_ego = P["agents"][k, a, 2], states[k, 2]
        rel_v = P["speed"][k, a] * np.array([np.cos(th), np.sin(th)]) \
            - v[k] * np.array([np.cos(th_ego), np.sin(th_ego)])
        closing = rel_v @ (boxes[k, :2] - P["agents"][k, a, :2]) > 0
        if closing and polygons_overlap(ego[k, 2:4], box):
            continue                                                         # rear-ended
        off_road = not points_in_any(ego[k], P["drivable"]).all()
        lane_d = _lane_distance(boxes[k:k + 1, :2], states[k:k + 1, 2], scene, own_direction=False)
        if off_road or lane_d[0] > (scene.lane_width - EGO_WIDTH) / 2:
            return 0.0                                                       # lateral, at fault
    return score


def drivable_area(plan, scene):
    """DAC: 1 if all four footprint corners stay inside the union of the drivable polygons at
    all 41 states, else 0. (As NAVSIM. With no drivable polygons every plan scores 0.)"""
    corners = ego_corners(plan_states(plan, scene)).reshape(-1, 2)           # (41·4, 2)
    return float(points_in_any(corners, prepare(scene)["drivable"]).all())


def driving_direction(plan, scene):
    """DDC: sum the distance the ego center drives while in no lane of its own direction (not
    within lane_width/2 of a centerline pointing within 90° of its heading), states inside
    intersections skipped; the maximum over any 1-s window gives < 2 m → 1, < 6 m → 0.5, else 0.
    (NAVSIM: the same brackets, on lane polygons.)"""
    P, states = prepare(scene), plan_states(plan, scene)
    center = ego_boxes(states)[:, :2]                                        # (41, 2)
    own = _lane_distance(center, states[:, 2], scene) <= scene.lane_width / 2
    wrong = ~own & ~points_in_any(center, P["intersections"])                # (41,)
    step = np.linalg.norm(np.diff(center, axis=0), axis=1) * wrong[1:]       # (40,) m per interval
    csum = np.concatenate([[0.0], np.cumsum(step)])
    worst = (csum[DDC_WINDOW:] - csum[:-DDC_WINDOW]).max()                   # max over 1-s windows
    return 1.0 if worst < DDC_BRACKETS[0] else 0.5 if worst < DDC_BRACKETS[1] else 0.0


def traffic_light(plan, scene):
    """TLC: 0 if the footprint overlaps a stop area while its light is red, at any of the 41
    states (t = 0 included), else 1; an exact SAT test against the convex stop areas.
    (NAVSIM: the red lane connectors on the ego's route.)"""
    P = prepare(scene)
    ego = ego_corners(plan_states(plan, scene))                              # (41, 4, 2)
    lo, hi = ego.min((0, 1)), ego.max((0, 1))                                # box around the drive
    for i, area in enumerate(P["stops"]):
        red = P["stop_red"][:, i]
        if not red.any() or (area.max(0) < lo).any() or (area.min(0) > hi).any():
            continue
        if polygons_overlap(ego[red], area[None]).any():
            return 0.0
    return 1.0


# ----------------------------------------------------------------------------- quality sub-metrics
def ego_progress(plan, scene):
    """EP = clip(plan progress / expert progress, 0, 1); progress is the route arc length from
    the current pose's projection to the last state's (rear axle). EP = 1 if the expert gains
    < 5 m or there is no route. (NAVSIM: the PDM-Closed planner is the reference.)"""
    P = prepare(scene)
    ref = P["expert_progress"]
    if P["route"] is None or ref < EP_MIN_PROGRESS:
        return 1.0
    return float(np.clip(_route_progress(plan_states(plan, scene), P) / ref, 0.0, 1.0))


def time_to_collision(plan, scene):
    """TTC: at each state k, push the ego box along its heading at its current speed by 0.3,
    0.6, 0.9 s and test it against the agent boxes at those times (index k + 3/6/9, clipped to
    40); 0 on any overlap with an agent whose center is ahead of the ego's rear axle at k, while
    the ego moves and has not touched that agent yet, else 1. (NAVSIM: static objects too.)"""
    P, states = prepare(scene), plan_states(plan, scene)
    T, v = len(states), _lon_speed(states)
    heading = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], -1)     # (41, 2)
    # once touched, an agent is NC's business: a replayed agent can drive on through the ego
    touched = boxes_overlap(ego_boxes(states)[:, None], P["agents"]) & P["valid"]
    touched = np.logical_or.accumulate(touched, axis=0)                      # (41, A)
    ahead = ((P["agents"][:, :, :2] - states[:, None, :2]) * heading[:, None]).sum(-1) > 0
    watch = ahead & P["valid"] & ~touched & (np.abs(v) >= STOP_SPEED)[:, None]  # (41, A)
    for step in TTC_STEPS:
        proj = states.copy()
        proj[:, :2] += (v * step * DT)[:, None] * heading                    # ego pushed ahead
        j = np.minimum(np.arange(T) + step, T - 1)                           # future agent index
        hit = boxes_overlap(ego_boxes(proj)[:, None], P["agents"][j])         # (41, A)
        if (hit & P["valid"][j] & watch).any():
            return 0.0
    return 1.0


def lane_keeping(plan, scene):
    """LK: 0 if the ego center stays > 0.5 m from the nearest own-direction (non-connector)
    centerline for 2 s straight (21 consecutive states, 20 intervals), states inside
    intersections breaking the run, else 1. (NAVSIM: the same, on its lane centerline.)"""
    P, states = prepare(scene), plan_states(plan, scene)
    center = ego_boxes(states)[:, :2]
    off = _lane_distance(center, states[:, 2], scene, road_only=True) > LK_MAX_OFFSET
    off &= ~points_in_any(center, P["intersections"])
    return 0.0 if _longest_run(off) >= LK_STEPS + 1 else 1.0


@lru_cache(maxsize=64)
def _savgol_matrix(n, window, order, deriv):
    """(n, n) matrix M with M @ y = the deriv-th derivative (per sample) of a Savitzky–Golay fit:
    at each sample a degree-`order` least-squares polynomial through the `window` nearest
    samples (the window shifted inwards at the ends, like scipy's mode='interp')."""
    window = min(window, n if n % 2 else n - 1)
    order, h = min(order, window - 1), window // 2
    M = np.zeros((n, n))
    for i in range(n):
        s = int(np.clip(i - h, 0, n - window))
        offsets = np.arange(s, s + window, dtype=np.float64) - i              # samples around i
        V = offsets[:, None] ** np.arange(order + 1)                          # (window, order+1)
        # p(τ) = Σ_j c_j τ^j, c = pinv(V) y, so p^(d)(0) = d! c_d
        M[i, s:s + window] = factorial(deriv) * np.linalg.pinv(V)[deriv]
    return M


def kinematics(states):
    """Rear-axle states (T, 3) at 10 Hz → dict of (T,) signals from chained SG derivatives:
    lon_acc, lat_acc, acc (|a|), jerk (d|a|/dt, nuPlan's jerk), lon_jerk, yaw_rate, yaw_acc."""
    T = len(states)
    d1 = _savgol_matrix(T, SG_WINDOW, 2, 1) / DT                              # d/dt
    d2 = _savgol_matrix(T, SG_WINDOW, 3, 2) / DT ** 2                         # d²/dt²
    yaw = np.unwrap(states[:, 2])
    acc = d1 @ (d1 @ states[:, :2])                                           # (T, 2) m/s²
    c, s = np.cos(yaw), np.sin(yaw)
    lon_acc, lat_acc = acc[:, 0] * c + acc[:, 1] * s, -acc[:, 0] * s + acc[:, 1] * c
    mag = np.linalg.norm(acc, axis=1)
    return dict(lon_acc=lon_acc, lat_acc=lat_acc, acc=mag, jerk=d1 @ mag, lon_jerk=d1 @ lon_acc,
                yaw_rate=d1 @ yaw, yaw_acc=d2 @ yaw)


def history_comfort(plan, scene):
    """HC: 1 if every sample of the logged history + the interpolated plan (10 Hz, the current
    state once) lies strictly inside nuPlan's comfort bounds, else 0. (NAVSIM: on LQR-tracked
    states, with one polynomial fit over the whole horizon.)"""
    P = prepare(scene)
    hist = to_world(P["history"][:-1], scene.ego_pose)                       # less the current pose
    k = kinematics(np.concatenate([hist, plan_states(plan, scene)]))         # (Hh + 40, 3)
    inside = [(k["lon_acc"] > LON_ACC_BOUNDS[0]) & (k["lon_acc"] < LON_ACC_BOUNDS[1]),
              np.abs(k["lat_acc"]) < MAX_LAT_ACC, np.abs(k["jerk"]) < MAX_JERK,
              np.abs(k["lon_jerk"]) < MAX_LON_JERK, np.abs(k["yaw_acc"]) < MAX_YAW_ACC,
              np.abs(k["yaw_rate"]) < MAX_YAW_RATE]
    return float(all(ok.all() for ok in inside))


def extended_comfort(plan, scene, prev_plan, prev_scene):
    """EC: compare this plan (t … t+4 s) with the previous scene's plan (t−0.5 … t+3.5 s), both
    in the world frame at 10 Hz, on their 36 shared states: 1 if the RMS differences of the
    acceleration magnitude ≤ 0.7, jerk ≤ 0.5, yaw rate ≤ 0.1 and yaw acceleration ≤ 0.1, else 0.
    (NAVSIM: the same bounds, on tracked states.)"""
    shift = int(round(PLAN_DT / DT))                                         # 5 states = 0.5 s
    now = kinematics(plan_states(plan, scene))
    before = kinematics(plan_states(prev_plan, prev_scene))
    for key, bound in EC_BOUNDS.items():
        if np.sqrt(np.mean((now[key][:N_STATES - shift] - before[key][shift:]) ** 2)) > bound:
            return 0.0
    return 1.0


# ----------------------------------------------------------------------------- EPDMS
def sub_metrics(plan, scene, prev_plan=None, prev_scene=None):
    """The nine raw sub-metrics (before the human filter); ec is None without a previous scene."""
    assert (prev_plan is None) == (prev_scene is None), \
        "EC needs both prev_plan and prev_scene (the scene 0.5 s earlier), or neither"
    m = dict(nc=no_collision(plan, scene), dac=drivable_area(plan, scene),
             ddc=driving_direction(plan, scene), tlc=traffic_light(plan, scene),
             ep=ego_progress(plan, scene), ttc=time_to_collision(plan, scene),
             lk=lane_keeping(plan, scene), hc=history_comfort(plan, scene), ec=None)
    if prev_scene is not None:
        m["ec"] = extended_comfort(plan, scene, prev_plan, prev_scene)
    return m


def epdms_scores(m):
    """(EPDMS, EPDMS†) of one scene's sub-metrics, b = 1 iff m['ec'] is not None."""
    b = 0.0 if m["ec"] is None else 1.0
    ec = 0.0 if m["ec"] is None else m["ec"]
    # Eq. 26: EPDMS† = (5 EP + 5 TTC + 2 LK + 2 HC + 2 b EC) / (14 + 2 b)
    dagger = (5 * m["ep"] + 5 * m["ttc"] + 2 * m["lk"] + 2 * m["hc"] + 2 * b * ec) / (14 + 2 * b)
    # Eq. 25: EPDMS = NC · DAC · DDC · TLC · EPDMS†
    return m["nc"] * m["dac"] * m["ddc"] * m["tlc"] * dagger, dagger


def score_scene(plan, scene, prev_plan=None, prev_scene=None):
    """Score one (8, 3) ego-frame plan → dict nc … ec (ec None without prev_scene), epdms and
    epdms_dagger. Human filter: each sub-metric on which the logged expert (with
    prev_scene.expert as its previous plan) scores 0 is set to 1 for the plan. The expert's
    scores are cached on the scene, so scoring many candidates costs one expert pass."""
    P = prepare(scene)
    cache = P.get("expert_metrics")
    if cache is None or cache[0] is not prev_scene:
        prev_expert = None if prev_scene is None else prev_scene.expert
        cache = (prev_scene, sub_metrics(scene.expert, scene, prev_expert, prev_scene))
        P["expert_metrics"] = cache
    m = sub_metrics(plan, scene, prev_plan, prev_scene)
    for key in KEYS:
        if m[key] is not None and cache[1][key] == 0:
            m[key] = 1.0
    m["epdms"], m["epdms_dagger"] = epdms_scores(m)
    return m


def aggregate(results):
    """Mean of every key over a list of score_scene dicts, in percent; a key that is None in
    some scenes (ec) is averaged over the scenes that have it, and is None if none does."""
    assert len(results) > 0, "aggregate() got an empty list; score at least one scene first"
    out = {}
    for key in results[0]:
        vals = [r[key] for r in results if r[key] is not None]
        out[key] = 100.0 * float(np.mean(vals)) if vals else None
    return out


# ----------------------------------------------------------------------------- open-loop metrics
def displacement_errors(plan, gt):
    """Final-pose errors of plans (N, 8, 3) or (8, 3) against gt (N or 1 of them), in the ego
    frame, averaged over N: fde = ‖p_8 − p^gt_8‖, dx = |x_8 − x^gt_8|, dy = |y_8 − y^gt_8| (m),
    dtheta_deg = |wrap(θ_8 − θ^gt_8)| (degrees)."""
    plan = np.asarray(plan, np.float64).reshape(-1, 8, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 8, 3)
    assert len(gt) in (1, len(plan)), \
        f"{len(plan)} plans vs {len(gt)} ground truths; give one gt per plan, or a single one"
    d = plan[:, -1] - gt[:, -1]                                              # (N, 3)
    dth = np.abs((d[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    return dict(fde=float(np.hypot(d[:, 0], d[:, 1]).mean()), dx=float(np.abs(d[:, 0]).mean()),
                dy=float(np.abs(d[:, 1]).mean()), dtheta_deg=float(np.degrees(dth).mean()))


def hit_rate(costs, gt_index, ks=(1, 5)):
    """Eq. 28, in percent: HitRate@k = (1/Q) Σ_n 1[rank(C_n^gt) ≤ k]. costs (Q, N+1) holds the
    planning costs of N vocabulary candidates plus the ground truth at column gt_index (an int or
    (Q,) ints). rank = 1 + the number of OTHER candidates costing ≤ the ground truth: ties count
    against it, so the GT hits @k only if it is strictly cheaper than all but k − 1 others."""
    costs = np.asarray(costs, np.float64)
    assert costs.ndim == 2 and np.isfinite(costs).all(), \
        f"costs must be a finite (scenes, candidates + 1) array, got shape {costs.shape}"
    Q, C = costs.shape
    gt_index = np.broadcast_to(np.asarray(gt_index), (Q,))
    assert ((gt_index >= 0) & (gt_index < C)).all(), f"gt_index must lie in [0, {C})"
    gt_cost = costs[np.arange(Q), gt_index]                                  # (Q,)
    rank = (costs <= gt_cost[:, None]).sum(1)                                # the GT counts itself
    return {f"hit@{k}": 100.0 * float((rank <= k).mean()) for k in ks}
