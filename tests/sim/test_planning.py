"""Planning code: dwell-time predictions against the switched loop, world geometry and
coverage, OMPL Dubins motions, smoothing into a reference (Assumption 3.5), and tours."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from pipeline.planning import dwell as dw
from pipeline.planning import tours
from pipeline.planning.dubins import DubinsPlanner, dubins_lengths
from pipeline.planning.reference import hann, timeline, to_reference
from pipeline.planning.sensor import Sensor, to_world
from pipeline.planning.world import Raster, World, coverage_curve, covered, problems
from pipeline.sim import nonholonomic as nh
from pipeline.sim.bounds_ch3 import BoundParams
from pipeline.sim.disturbance import sinusoid_disturbance
from pipeline.sim.tour import Reference, exploration_reference

WP = np.array([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0], [4.5, 2.6], [1.5, 2.6]])
DBAR = np.array([0.01, 0.01, 0.01])
CP = nh.ControllerParams(
    k_s=1.0,
    k_n2=20.0,
    k1_hat=1.0,
    k2_hat=1.0,
    alpha0=0.2,
    alpha1=1.0,
    eps1=0.05,
    alpha2=0.2,
    alpha3=1.0,
    eps2=0.05,
    dbar3=0.01,
    dbar4=0.025,
)
BP = BoundParams(
    k_s=1.0,
    k_n2=20.0,
    k1_hat=1.0,
    k2_hat=1.0,
    alpha0=0.2,
    eps1=0.05,
    alpha2=0.2,
    eps2=0.05,
    dbar=float(np.linalg.norm(DBAR)),
    c=0.8,
    e_M=2.0,
    e_T=1.0,
)
MODEL = dw.SwitchModel(bp=BP, alpha1=1.0, alpha3=1.0, dbar_xy=float(np.hypot(0.01, 0.01)), dbar_th=0.01)
BOX = nh.ProjectionBox(lo=np.array([-2.0, -2.0, -6.3]), hi=np.array([8.0, 5.0, 12.6]), layer=0.2)
ERROR0 = np.array([0.05, -0.05, 0.05])
AREA = [[-1.5, -1.5], [7.5, -1.5], [7.5, 4.1], [-1.5, 4.1]]


def loop(ref: Reference, draws: int) -> nh.LoopResult:
    dist = sinusoid_disturbance(np.random.default_rng(4), draws, 3, DBAR)
    return nh.simulate(ref, np.tile(ref.q_d[0] + ERROR0, (draws, 1)), CP, BP, nh.Plant(WP, 0.8, BOX), dist)


@pytest.fixture(scope="module")
def tour_run():
    ref = exploration_reference(WP, speed=0.5, omega_peak=1.5, laps=1.0, h=0.01)
    return ref, loop(ref, 8)


def switch_table(res: nh.LoopResult, t_end: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per switch index: the largest ||rho||^2 over draws, and draw 0's interval durations."""
    draw, t, rho = res.events["draw"], res.events["t"], res.events["rho_sq"]
    per = [rho[draw == d] for d in range(int(draw.max()) + 1)]
    n = min(len(p) for p in per)
    t0 = t[draw == 0]
    return np.max([p[:n] for p in per], axis=0), np.diff(np.append(t0, t_end))[:n], t0


def test_predicted_switch_errors_bound_the_loops_and_the_first_is_exact(tour_run):
    ref, res = tour_run
    worst, durations, _ = switch_table(res, float(res.t[-1]))
    rho0 = dw.initial_rho_sq(ERROR0, float(ref.q_d[0, 2]), MODEL)
    assert rho0 == pytest.approx(worst[0], rel=1e-12)  # the loop's own first arrival
    pred = dw.predict(durations, rho0, MODEL)
    assert pred.feedback.tolist() == [i % 2 == 0 for i in range(len(durations))]
    assert np.all(worst <= pred.rho_sq + 1e-12)
    # hence the predicted (3-72) maxima are below the loop's and the (3-78) minima above
    loop_bound = res.events["bound"][res.events["draw"] == 0][: len(durations)]
    fb = pred.feedback
    assert np.all(pred.bound[~fb] <= loop_bound[~fb]) and np.all(pred.bound[fb] >= loop_bound[fb] - 1e-12)


def test_drift_bound_holds_on_dead_reckoning(tour_run):
    ref, res = tour_run
    tr, t = res.trace, res.t
    _, _, switches = switch_table(res, float(t[-1]))
    departures = switches[1::2]
    since = t - departures[np.clip(np.searchsorted(departures, t, side="right") - 1, 0, None)]
    u = ~tr["phi"] & (t >= departures[0])
    p, th = dw.drift_bound(since[u], MODEL)
    err = tr["q"][u] - tr["q_hat"][u]
    assert np.all(np.linalg.norm(err[:, :2], axis=1) <= p + 1e-9)
    assert np.all(np.abs(err[:, 2]) <= th + 1e-9)
    # far tighter than (3-76) after a few seconds
    assert float(np.hypot(*dw.drift_bound(3.0, MODEL))) < 0.2 * float(
        np.sqrt(2 * BP.eps / BP.lambda_u * np.expm1(3 * BP.lambda_u))
    )


def test_long_excursions_need_longer_visits_and_longest_excursion_caps_them():
    """Past the (3-68) decay (about 2 s) the dead-reckoning drift dominates the arrival error."""
    dep = dw.departure_rho_sq(0.05, 2.0, MODEL)
    arr = dw.arrival_rho_sq(dep, np.array([2.0, 2.5, 3.0, 4.0]), MODEL)
    assert np.all(np.diff(arr) > 0) and np.all(np.diff(dw.min_dwell(arr, MODEL)) > 0)
    longest = dw.longest_excursion(MODEL)
    assert dw.max_dwell(dep, MODEL) <= longest <= float(dw.max_dwell(0.0, MODEL))
    uncertifiable = dataclasses.replace(MODEL, bp=dataclasses.replace(BP, e_M=0.5))
    assert float(dw.max_dwell(0.01, uncertifiable)) == 0.0  # beta_7 >= e_M: a planner must not leave


def test_calibration_factor_is_the_worst_observed_ratio_with_safety_capped_at_one():
    durations = np.array([1.5, 2.8, 2.0, 2.9, 2.0])
    pred = dw.predict(durations, 0.03, MODEL).rho_sq
    # columns: first arrival (exact), departure, arrival, departure, arrival
    observed = np.stack([pred * [1.0, 0.5, 0.4, 0.3, 0.6], pred * [1.0, 0.2, 0.5, 0.45, 0.1]])
    dep, arr = dw.calibration(durations, observed, 0.03, MODEL, safety=0.25)
    assert dep == pytest.approx(0.5 * 1.25) and arr == pytest.approx(0.6 * 1.25)
    assert dw.calibration(durations, 2 * observed, 0.03, MODEL, safety=0.25) == (1.0, 1.0)  # never above 1
    scaled = dataclasses.replace(MODEL, scale_departure=dep)
    assert dw.departure_rho_sq(0.05, 2.0, scaled) == pytest.approx(
        dep * dw.departure_rho_sq(0.05, 2.0, MODEL)
    )


def straight(x0: float, x1: float, y: float, n: int = 41) -> np.ndarray:
    """Poses along a straight east-bound line."""
    return np.column_stack([np.linspace(x0, x1, n), np.full(n, y), np.zeros(n)])


def test_world_denied_area_coverage_and_raster():
    w = World.of(AREA, [[[2.6, 1.0], [3.4, 1.0], [3.4, 1.6], [2.6, 1.6]]], WP, 0.8)
    assert w.denied.area == pytest.approx(9 * 5.6 - 5 * np.pi * 0.64 - 0.48, rel=2e-3)
    disc = Sensor.disc(0.2)
    line = straight(2.0, 4.0, -1.0)  # clear of regions and obstacles
    assert covered(line, disc, w.denied).area == pytest.approx(2 * 0.2 * 2 + np.pi * 0.04, rel=1e-2)
    ceiling = disc.ceiling(2.0, 1.0, 1.5, w.denied.area) * w.denied.area  # attained by the straight line
    assert covered(line, disc, w.denied).area <= ceiling + 1e-12
    assert covered(line, disc, w.denied).area == pytest.approx(ceiling, rel=1e-2)
    bent = np.array([[2.0, -1.0, 0.0], [3.0, -1.0, 0.0], [2.5, -0.6, 2.5]])  # 2.0 m that overlap themselves
    assert covered(bent, disc, w.denied).area < ceiling
    assert disc.ceiling(1e6, 1.0, 1.5, w.denied.area) == 1.0
    free = Raster.of(w.free(0.1), w.area.bounds, 0.05)
    assert free(np.array([3.0, 0.0]), np.array([1.3, -1.0])).tolist() == [False, True]  # obstacle, free
    assert not free(np.array([100.0]), np.array([0.0]))[0]


@pytest.mark.parametrize(
    "area, obstacles, centers, key, words",
    [
        ([[10, 10], [12, 10], [12, 12], [10, 12]], [], WP, "area", "no feedback region"),
        (AREA, [[[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3]]], WP, "obstacles.0", "covers a landmark"),
    ],
)
def test_world_problems_name_the_key(area, obstacles, centers, key, words):
    found = list(
        problems(
            World.of(area, obstacles, centers, 0.8),
            {"area": "area", "obstacles": "obstacles"},
        )
    )
    assert [k for k, _ in found] == [key] and words in found[0][1]
    adjacent = [[0.8, -1.0], [2.0, -1.0], [2.0, 1.0], [0.8, 1.0]]  # touches F_1 only at its edge
    assert not list(problems(World.of(adjacent, [], WP, 0.8), {"area": "a", "obstacles": "o"}))


@pytest.fixture(scope="module")
def free_world():
    w = World.of(AREA, [[[2.6, 1.0], [3.4, 1.0], [3.4, 1.6], [2.6, 1.6]]], WP, 0.8)
    return w, Raster.of(w.free(0.1), w.area.bounds, 0.02)


def test_dubins_lengths_samples_and_rrt_detour(free_world):
    _, free = free_world
    with DubinsPlanner(0.4, free, seed=3, resolution=0.02, iterations=200) as dub:
        a, b = np.array([2.0, 1.3, 0.0]), np.array([4.0, 1.3, 0.0])
        direct, length = dub.sample(a, b, 0.05)
        assert length == pytest.approx(2.0) and not dub.valid(direct)  # straight through the obstacle
        np.testing.assert_allclose(direct[[0, -1]], [a, b], atol=1e-9)
        assert dub.length(a, np.array([2.0, 2.0, np.pi])) >= 0.7  # at least the straight-line distance
        poses, detour = dub.detour(a, b, 0.05)
        assert dub.valid(poses) and detour > 2.0
        np.testing.assert_allclose(poses[-1], b, atol=1e-6)
    with DubinsPlanner(0.4, free, seed=3, resolution=0.02, iterations=200) as dub:
        again = dub.detour(a, b, 0.05)[0]
    np.testing.assert_array_equal(poses, again)  # one seed, one path


def test_closed_form_dubins_lengths_equal_ompls(free_world):
    # random pairs, plus the tolerance cases: coincident points, equal headings, headings
    # a full turn apart, and points a hair apart
    rng = np.random.default_rng(5)
    n = 3000
    starts = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(-7, 7, n)]
    ends = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(-7, 7, n)]
    starts[:300, :2] = ends[:300, :2] + rng.normal(0, 1e-4, (300, 2))
    starts[300:400] = ends[300:400]
    starts[400:500, 2] = ends[400:500, 2] + 2 * np.pi
    starts[500:600, 2] = ends[500:600, 2]
    with DubinsPlanner(0.47, free_world[1], seed=1, resolution=0.02, iterations=10) as dub:
        a, b = dub.space.allocState(), dub.space.allocState()
        ompl = np.array([dub.space.distance(dub._set(a, p), dub._set(b, q)) for p, q in zip(starts, ends)])
        np.testing.assert_allclose(dub.lengths(starts, ends), ompl, rtol=0, atol=1e-12)
        i, j = rng.integers(0, n, 50), rng.integers(0, n, 50)
        np.testing.assert_array_equal(dub.pair_lengths(starts, ends, i, j), dub.lengths(starts[i], ends[j]))
    np.testing.assert_allclose(dubins_lengths(starts, ends, 0.47), ompl, rtol=0, atol=1e-12)


def test_ompl_objects_are_released_before_exit():
    script = (
        "import numpy as np\n"
        "from pipeline.planning.dubins import DubinsPlanner\n"
        "from pipeline.planning.world import Raster, World\n"
        "box, tri = [[0, 0], [4, 0], [4, 4], [0, 4]], [[1.5, 1.5], [2.5, 1.5], [2.5, 2.5]]\n"
        "w = World.of(box, [tri], [[0.5, 0.5]], 0.3)\n"
        "free = Raster.of(w.free(0.05), w.area.bounds, 0.05)\n"
        "with DubinsPlanner(0.3, free, 1, 0.05, 50) as d:\n"
        "    d.detour(np.array([1.0, 2.0, 0.0]), np.array([3.0, 2.0, 0.0]), 0.1)\n"
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "leaked" not in res.stderr and "Warning" not in res.stderr, res.stderr


def test_reference_satisfies_3_6_and_assumption_3_5():
    s = np.linspace(0.0, 4.0, 81)
    heading = np.where(s < 2.0, 0.0, (s - 2.0) / 0.5)  # straight, then a left turn of radius 0.5
    x = np.where(s < 2.0, s, 2.0 + 0.5 * np.sin(heading))
    y = np.where(s < 2.0, 0.0, 0.5 * (1 - np.cos(heading)))
    ref = to_reference(np.column_stack([x, y, heading]), s, 0.5, 0.01, 7.0, 0.6)
    assert np.abs(ref.v_d[:, 1]).max() <= 1.0 + 1e-9  # omega = v / R
    assert np.abs(ref.dv_d[:, 1]).max() <= 2 * 1.0 / 0.6 + 1e-6  # one jump of 1 rad/s, Hann peak 2/width
    dq = np.gradient(ref.q_d, ref.h, axis=0)[5:-5]
    s_v = np.stack(
        [np.cos(ref.q_d[:, 2]) * ref.v_d[:, 0], np.sin(ref.q_d[:, 2]) * ref.v_d[:, 0], ref.v_d[:, 1]], axis=1
    )[5:-5]
    np.testing.assert_allclose(dq, s_v, atol=2e-3)
    assert abs(ref.q_d[-1, 2] - 3.0) < 1e-9 and hann(0.6, 0.005).sum() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shorter"):
        to_reference(np.column_stack([x, y, heading]), s, 0.5, 0.01, 9.0, 0.6)


def test_smoothed_heading_has_no_offset_when_the_turn_rate_changes_at_the_start():
    # 0.1 m of a right turn (radius 0.5), then straight: the rate changes 0.2 s after the start,
    # within half the 0.6 s kernel; beyond the kernel the smoothed heading must be the planned one
    s = np.linspace(0.0, 4.0, 401)
    heading = -np.minimum(s, 0.1) / 0.5
    x = np.where(s < 0.1, 0.5 * np.sin(-heading), 0.5 * np.sin(0.2) + (s - 0.1) * np.cos(0.2))
    y = np.where(s < 0.1, 0.5 * (np.cos(heading) - 1), 0.5 * (np.cos(0.2) - 1) - (s - 0.1) * np.sin(0.2))
    ref = to_reference(np.column_stack([x, y, heading]), s, 0.5, 0.01, 7.0, 0.6)
    np.testing.assert_allclose(ref.q_d[ref.t > 0.2 + 0.3, 2], -0.2, atol=1e-9)
    gap = np.hypot(ref.q_d[:, 0] - np.interp(0.5 * ref.t, s, x), ref.q_d[:, 1] - np.interp(0.5 * ref.t, s, y))
    assert gap.max() < 0.01  # the path does not drift away from the plan


CAMERA = Sensor.from_camera(1.5, 60.0, 96, 96, 0.25, 90.0)  # the chapter-3 camera, 1.5 m range


def test_tours_start_loitering_with_the_sensor_looking_out_and_room_to_turn_that_way():
    assert CAMERA.side == 1 and Sensor.disc(0.5).side == 0
    assert Sensor.from_camera(1.5, 60.0, 96, 96, 0.25, -90.0).side == -1
    assert tours.outward_sense(CAMERA) == -1 and tours.outward_sense(Sensor.disc(0.5)) == 1
    w = World.of(AREA, [], WP, 0.8)
    pose = tours.start_pose(w, small_spec(10.0), -1)
    assert np.allclose(pose, [0.6, 0.0, -np.pi / 2])  # clockwise on the loiter circle at angle 0
    lo, hi = -5.8, 12.1
    cw = tours.start_heading(small_spec(10.0, sensor=CAMERA), -np.pi / 2)
    assert cw == pytest.approx(-np.pi / 2 + 4 * np.pi) and hi - tours.LINGER_RAD >= cw > hi - 2 * np.pi
    mid = tours.start_heading(small_spec(10.0), np.pi / 2)  # the disc: the middle of the limits
    assert mid == pytest.approx(np.pi / 2) and abs(mid - 0.5 * (lo + hi)) <= np.pi


def test_camera_footprint_is_the_visible_floor_wedge():
    cam = CAMERA
    assert cam.near == pytest.approx(0.25 / np.tan(np.radians(30)))  # bottom image row meets the floor
    assert cam.half_fov == pytest.approx(np.radians(30))  # square image: horizontal field = vertical
    # sector of half angle 30 deg minus the triangle in front of the near line
    assert cam.area == pytest.approx(cam.half_fov * 1.5**2 - cam.near**2 * np.tan(cam.half_fov), rel=1e-4)
    # looks left: (0, 1) is on the axis; behind, right, too near and too far are not seen
    xb, yb = np.array([0.0, 0.0, 0.0, 0.0, 0.9, 0.3]), np.array([1.0, -1.0, 0.3, 1.6, 0.9, 1.4])
    assert cam.contains(xb, yb).tolist() == [True, False, False, False, False, True]
    assert cam.swath == pytest.approx(1.5 - cam.near)  # a straight line sweeps [near, range] sideways
    # a range inside the near line's corners leaves a circular segment
    short = Sensor.from_camera(0.46, 60.0, 96, 96, 0.25, 0.0)
    a = np.arccos(short.near / 0.46)
    assert short.area == pytest.approx(0.46**2 * (a - np.sin(a) * np.cos(a)), rel=1e-4)


def test_seen_cells_are_the_cells_inside_each_footprint():
    from scipy.spatial import cKDTree

    cells = Raster.of(Polygon(AREA), Polygon(AREA).bounds, 0.05).centres()
    poses = np.array([[2.0, 1.0, 0.3], [5.0, 2.0, -2.0]])
    for sensor in (Sensor.disc(0.5), CAMERA):
        idx, owner = sensor.seen(cKDTree(cells), cells, poses)
        for k, pose in enumerate(poses):
            inside = shapely.contains_xy(Polygon(to_world(pose[None], sensor.vertices(512))[0]), *cells.T)
            assert sorted(idx[owner == k]) == np.flatnonzero(inside).tolist()
            assert inside.sum() * 0.05**2 == pytest.approx(sensor.area, rel=0.05)


def test_camera_coverage_and_its_sweep_bound():
    w = World.of(AREA, [], WP, 0.8)
    line = straight(2.0, 4.0, -1.0)  # east-bound: the camera looks north
    area = CAMERA.swept(line).area
    assert area == pytest.approx(CAMERA.area + 2.0 * CAMERA.swath, rel=1e-3)  # a translated convex set
    assert CAMERA.sweep_rate(1.0, 0.0) == pytest.approx(CAMERA.swath, rel=1e-6)
    assert area <= CAMERA.ceiling(2.0, 1.0, 0.0, area) * area + 1e-9
    assert covered(line, CAMERA, w.denied).area < area  # part of it is a feedback region
    # turning clockwise, the camera on the outside of the turn sweeps faster than a straight line...
    assert CAMERA.sweep_rate(0.7, -1.5) > CAMERA.sweep_rate(0.7, 0.0)
    # ...and a clockwise arc (0.7 m/s, -1.0 rad/s, 3 s) stays below the bound at that turn rate
    # (which it nearly attains: its footprints never overlap; the hulls over-count by < 0.1 %)
    tt = np.linspace(0, 3.0, 31)
    th = -1.0 * tt
    arc = np.column_stack([3.0 - 0.7 * np.sin(th), 1.0 + 0.7 * np.cos(th) - 0.7, th])
    swept = CAMERA.swept(arc).area
    assert swept > CAMERA.swept(straight(3.0, 3.0 + 2.1, 1.0)).area
    assert swept <= (CAMERA.area + 3.0 * CAMERA.sweep_rate(0.7, -1.0)) * (1 + 1e-3)
    # coverage over time grows to the whole path's
    t, frac = coverage_curve(np.linspace(0, 2.0, len(line)), line, CAMERA, w.denied, 7)
    final = covered(line, CAMERA, w.denied).area / w.denied.area
    assert (np.diff(frac) >= -1e-12).all() and frac[-1] == pytest.approx(final, rel=1e-9)


def test_timeline_alternates():
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [3.1, 0.0]])
    starts, inside = timeline(xy, np.arange(5.0), np.array([[0.0, 0.0], [3.0, 0.0]]), 0.5)
    assert starts.tolist() == [0.0, 1.0, 3.0] and inside.tolist() == [True, False, True]


def small_spec(horizon: float, **kw) -> tours.Spec:
    base = dict(
        speed=0.6,
        omega_max=1.5,
        omega_u=1.5,
        margin=0.1,
        margin_s=0.1,
        ds=0.1,
        sensor=Sensor.disc(0.5),
        horizon=horizon,
        start_region=0,
        initial_error=tuple(ERROR0),
        loiter_radius=0.6,
        angles=8,
        offsets=(-0.5, 0.5),
        loiter_angles=8,
        via_points=4,
        viewpoint_spacing=0.6,
        headings=4,
        shortlist=8,
        heading_limits=(-5.8, 12.1),
    )
    return tours.Spec(**{**base, **kw})


@pytest.mark.parametrize(
    "policy, sensor",
    [(p, Sensor.disc(0.5)) for p in tours.POLICIES] + [("coverage", CAMERA)],
    ids=[*(f"{p}-disc" for p in tours.POLICIES), "coverage-camera"],
)
def test_dwell_aware_tours_keep_their_predicted_bounds(free_world, policy, sensor):
    w, free = free_world
    spec = small_spec(16.0, sensor=sensor)
    with (
        DubinsPlanner(spec.rho, free, seed=0, resolution=0.02, iterations=50) as inside,
        DubinsPlanner(spec.rho_u, free, seed=None, resolution=0.02, iterations=50) as outside,
    ):
        plan = tours.plan_dwell_aware(tours.Stations(w, spec, inside, outside, MODEL), MODEL, policy)
    visits = [s for s in plan.steps if s["kind"] == "visit"]
    trips = [s for s in plan.steps if s["kind"] == "excursion"]
    assert len(trips) >= 2 and len(visits) == len(trips) + 1
    for v in visits[:-1]:
        assert v["dwell_s"] >= v["min_dwell_s"] + spec.margin_s - 1e-9
    for e in trips:
        assert e["duration_s"] <= e["max_dwell_s"] - spec.margin_s + 1e-9
    assert plan.s[-1] >= spec.speed * spec.horizon - 1e-9
    d_end = np.linalg.norm(plan.poses[-1, :2] - w.centers, axis=1).min()
    assert d_end <= 0.8 - spec.margin  # ends inside a (shrunk) feedback region
    assert free(plan.poses[:, 0], plan.poses[:, 1]).all()


def test_a_tour_confined_to_its_start_region_stays_so_at_every_tighter_budget(free_world):
    # the disturbance ladder (stages/planner/compute.plan_ladder) stops at the first level whose
    # tour is confined: a tighter (3-72) budget only removes first-step candidates, so every
    # level above must plan that same tour
    w, free = free_world
    spec = small_spec(16.0)

    def at(level: float) -> dw.SwitchModel:
        bp = dataclasses.replace(BP, dbar=float(np.sqrt(3)) * level)
        return dataclasses.replace(MODEL, bp=bp, dbar_xy=float(np.sqrt(2)) * level, dbar_th=level)

    with (
        DubinsPlanner(spec.rho, free, seed=0, resolution=0.02, iterations=50) as inside,
        DubinsPlanner(spec.rho_u, free, seed=None, resolution=0.02, iterations=50) as outside,
    ):
        stations = tours.Stations(w, spec, inside, outside, MODEL)
        plans = [tours.plan_dwell_aware(stations, at(level), "coverage") for level in (0.01, 0.2, 0.4, 0.8)]
    assert not plans[0].confined and any(s["kind"] == "excursion" for s in plans[0].steps)
    first = next(i for i, p in enumerate(plans) if p.confined)
    for p in plans[first:]:
        assert p.confined and np.array_equal(p.poses, plans[first].poses)
        assert not any(s["kind"] == "excursion" for s in p.steps)


def test_lawnmower_ignores_the_regions(free_world):
    w, free = free_world
    spec = small_spec(20.0)
    with DubinsPlanner(spec.rho_u, free, seed=0, resolution=0.02, iterations=200) as dub:
        plan = tours.plan_lawnmower(w, spec, dub)
    ref = to_reference(plan.poses, plan.s, spec.speed, 0.01, spec.horizon, 0.6)
    starts, inside = timeline(ref.q_d[:, :2], ref.t, w.centers, 0.7)
    longest_out = np.diff(np.append(starts, ref.t[-1]))[~inside].max()
    assert longest_out > dw.longest_excursion(MODEL)  # it stays out longer than any (3-72) maximum
