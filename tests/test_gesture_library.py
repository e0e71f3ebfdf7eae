"""Tests of the shipped scalpel gestures in ``lacero_sim.gestures`` and the program that makes them.

The gestures are for the built-in default tissue (``lacero_server.mesh.default_tissue.slab()``: top at z = 0,
x in [-0.06, 0.06], y in [-0.04, 0.04]). They must load with ``lacero_protocol.gesture.load``, be regenerated
byte-for-byte by ``python -m lacero_sim.gestures.make_gestures``, keep every cutting tip well inside the slab
and 3-5 mm under its top, and move at most 2.5 mm between samples; ``lacero_sim`` must not pull in numba,
trimesh or lacero_server.
"""

from __future__ import annotations

import ast
import math
import subprocess
import sys
from pathlib import Path

import pytest

import lacero_sim.gestures as gestures
from lacero_protocol.gesture import Gesture, load

NAMES = gestures.GESTURES
PACKAGE_DIR = Path(gestures.__file__).resolve().parent
RATE_HZ = 90.0
X_BOUNDS = (-0.05, 0.05)
Y_BOUNDS = (-0.03, 0.03)
Z_BOUNDS = (-0.005, -0.003)  # an active tip is 3-5 mm under the top surface
MAX_STEP = 0.0025
MIN_MOVING_STEP = 0.0015  # ~2 mm per sample: a moving step is not much shorter either
FORBIDDEN = ("numba", "trimesh", "lacero_server")


@pytest.fixture(scope="module")
def loaded() -> dict[str, Gesture]:
    return {name: load(gestures.path(name)) for name in NAMES}


def _rotate_y(q, length=1.0):
    """R(q) applied to (0, length, 0), q in x, y, z, w order."""
    x, y, z, w = q
    return (2 * (x * y - w * z) * length, (1 - 2 * (x * x + z * z)) * length, 2 * (y * z + w * x) * length)


def _active_runs(g: Gesture):
    """Maximal runs of consecutive active samples."""
    runs, run = [], []
    for s in g.samples:
        if s.active:
            run.append(s)
        elif run:
            runs.append(run)
            run = []
    if run:
        runs.append(run)
    return runs


def _travel(g: Gesture) -> float:
    return sum(math.dist(a.p, b.p) for run in _active_runs(g) for a, b in zip(run, run[1:]))


# -- the package ----------------------------------------------------------------------------------------------


def test_names_and_paths():
    assert NAMES == ("straight", "curved", "zigzag", "stop_and_go", "long")
    for name in NAMES:
        p = gestures.path(name)
        assert isinstance(p, Path) and p.is_file() and p.name == f"{name}.jsonl"
    assert gestures.PHYSICS_GESTURES == ("grab", "probe", "tear_and_grab")
    assert gestures.ALL == NAMES + gestures.PHYSICS_GESTURES
    assert sorted(f.stem for f in PACKAGE_DIR.glob("*.jsonl")) == sorted(gestures.ALL)


def test_unknown_name_is_a_value_error_naming_the_valid_ones():
    with pytest.raises(ValueError) as exc:
        gestures.path("spiral")
    for name in ("spiral", *gestures.ALL):
        assert name in str(exc.value)


def test_import_pulls_in_no_heavy_module():
    code = ("import lacero_sim.gestures, sys; "
            "assert not any(m.split('.')[0] in ('numba','trimesh','lacero_server') for m in sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    code_make = code.replace("lacero_sim.gestures,", "lacero_sim.gestures.make_gestures,")
    subprocess.run([sys.executable, "-c", code_make], check=True, timeout=60)


def test_generator_imports_only_stdlib_numpy_and_protocol():
    for source in (PACKAGE_DIR / "__init__.py", PACKAGE_DIR / "make_gestures.py"):
        for node in ast.walk(ast.parse(source.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                roots = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: inside lacero_sim.gestures
                    continue
                roots = [node.module.split(".")[0]]
            else:
                continue
            for root in roots:
                assert root in sys.stdlib_module_names or root in ("numpy", "lacero_protocol"), \
                    f"{source.name} imports {root}"


# -- the files ------------------------------------------------------------------------------------------------


def test_regenerating_reproduces_the_shipped_bytes(tmp_path):
    subprocess.run([sys.executable, "-m", "lacero_sim.gestures.make_gestures", "--out", str(tmp_path)],
                   check=True, timeout=120, capture_output=True)
    assert sorted(f.name for f in tmp_path.iterdir()) == sorted(f"{n}.jsonl" for n in gestures.ALL)
    for name in gestures.ALL:
        assert (tmp_path / f"{name}.jsonl").read_bytes() == gestures.path(name).read_bytes(), name


# -- the soft-body gestures -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name,tools,radius", [("grab", {"grabber"}, 0.005), ("probe", {"probe"}, 0.008),
                                               ("tear_and_grab", {"scalpel", "grabber"}, 0.005)])
def test_soft_body_gestures(name, tools, radius):
    g = gestures.load(name)
    assert {s.tool for s in g.samples} == tools and g.tool.radius == radius
    ts = [s.t for s in g.samples]
    assert all(b > a for a, b in zip(ts, ts[1:])) and ts[1] == pytest.approx(1 / 90, abs=1e-6)
    assert not g.samples[0].active and not g.samples[-1].active  # starts and ends let go
    # a grabber or probe moves as a hand does (at most 3.5 mm per 90 Hz sample, 32 cm/s; the scalpel plunges in
    # and lifts out in one sample, as in the scalpel gestures), and the tools stay over the slab
    for a, b in zip(g.samples, g.samples[1:]):
        if b.tool != "scalpel":
            assert math.dist(a.p, b.p) <= 0.0035
    for s in g.samples:
        assert abs(s.p[0]) <= 0.05 and abs(s.p[1]) <= 0.03 and s.p[2] <= 0.03
    active = [s for s in g.samples if s.active]
    # it lets go at least a second before its end, so a replay sees the tissue spring back
    assert g.samples[-1].t - active[-1].t >= 1.0


def test_tear_and_grab_cuts_first_then_pulls_one_lip_away_from_the_cut():
    g = gestures.load("tear_and_grab")
    kinds = [s.tool for s in g.samples]
    first_grab = kinds.index("grabber")
    assert set(kinds[:first_grab]) == {"scalpel"} and set(kinds[first_grab:]) == {"grabber"}
    cut = [s for s in g.samples if s.tool == "scalpel" and s.active]
    assert len(cut) == 31 and all(s.p[1] == 0.0 and s.p[2] == -0.004 for s in cut)
    held = [s for s in g.samples if s.tool == "grabber" and s.active]
    assert held[0].p[1] > 0 and held[-1].p[1] - held[0].p[1] == pytest.approx(0.01)  # +y lip pulled 1 cm


@pytest.mark.parametrize("name", NAMES)
def test_loads_as_a_scalpel_gesture(loaded, name):
    g = loaded[name]
    assert g.tool.kind == "scalpel" and g.tool.blade_length == pytest.approx(0.02)
    assert all(s.tool == "scalpel" for s in g.samples)
    assert sum(s.active for s in g.samples) >= 20
    assert gestures.load(name) == g
    with open(gestures.path(name), "rb") as f:
        assert b"\r" not in f.read()


@pytest.mark.parametrize("name", NAMES)
def test_time_strictly_increases_at_90_hz(loaded, name):
    ts = [s.t for s in loaded[name].samples]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert ts == [round(i / RATE_HZ, 6) for i in range(len(ts))]


@pytest.mark.parametrize("name", NAMES)
def test_starts_and_ends_lifted(loaded, name):
    g = loaded[name]
    for s in (g.samples[0], g.samples[-1]):
        assert not s.active and s.p[2] == pytest.approx(0.01)
    assert g.samples[1].active and g.samples[-2].active
    # the plunge in and the lift out are vertical
    assert g.samples[0].p[:2] == g.samples[1].p[:2] and g.samples[-1].p[:2] == g.samples[-2].p[:2]
    # an inactive sample is out of the tissue
    assert all(s.p[2] > 0 for s in g.samples if not s.active)


@pytest.mark.parametrize("name", NAMES)
def test_active_tips_in_bounds_and_blade_through_the_top(loaded, name):
    g = loaded[name]
    for s in g.samples:
        assert math.isclose(math.hypot(*s.q), 1.0, abs_tol=1e-9)
        if not s.active:
            continue
        x, y, z = s.p
        assert X_BOUNDS[0] <= x <= X_BOUNDS[1] and Y_BOUNDS[0] <= y <= Y_BOUNDS[1], (name, s)
        assert Z_BOUNDS[0] <= z <= Z_BOUNDS[1], (name, s)
        # the handle end stands above the top: the blade crosses the surface
        assert z + _rotate_y(s.q, g.tool.blade_length)[2] > 0.01, (name, s)


@pytest.mark.parametrize("name", NAMES)
def test_steps_are_about_2_mm_or_a_stop(loaded, name):
    stops = 0
    for run in _active_runs(loaded[name]):
        for a, b in zip(run, run[1:]):
            d = math.dist(a.p, b.p)
            if d == 0.0:
                assert a.q == b.q, "a stopped hand does not turn the blade either"
                stops += 1
            else:
                assert MIN_MOVING_STEP <= d <= MAX_STEP, (name, a, b, d)
    assert (stops > 0) == (name == "stop_and_go")


def _segments_cross(p1, p2, p3, p4) -> bool:
    """Whether the 2D segments p1p2 and p3p4 touch or cross."""
    def orient(a, b, c):
        v = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        return 0 if abs(v) < 1e-15 else (1 if v > 0 else -1)

    def on(a, b, c):  # c on segment ab, given collinear
        return min(a[0], b[0]) - 1e-12 <= c[0] <= max(a[0], b[0]) + 1e-12 and \
            min(a[1], b[1]) - 1e-12 <= c[1] <= max(a[1], b[1]) + 1e-12

    o1, o2, o3, o4 = orient(p1, p2, p3), orient(p1, p2, p4), orient(p3, p4, p1), orient(p3, p4, p2)
    if o1 != o2 and o3 != o4 and 0 not in (o1, o2, o3, o4):
        return True
    return (o1 == 0 and on(p1, p2, p3)) or (o2 == 0 and on(p1, p2, p4)) or \
        (o3 == 0 and on(p3, p4, p1)) or (o4 == 0 and on(p3, p4, p2))


@pytest.mark.parametrize("name", NAMES)
def test_paths_do_not_cross_themselves(loaded, name):
    pts = []
    for s in loaded[name].samples:
        if s.active and (not pts or s.p[:2] != pts[-1]):
            pts.append(s.p[:2])
    segs = list(zip(pts, pts[1:]))
    for i in range(len(segs)):
        for j in range(i + 2, len(segs)):
            assert not _segments_cross(*segs[i], *segs[j]), (name, segs[i], segs[j])


# -- the individual gestures ----------------------------------------------------------------------------------


def test_straight(loaded):
    act = [s for s in loaded["straight"].samples if s.active]
    assert all(s.p[1] == 0.0 for s in act)
    assert act[-1].p[0] - act[0].p[0] == pytest.approx(0.08)
    assert len(_active_runs(loaded["straight"])) == 1


def _lean_deg(s) -> float:
    """The blade's angle from vertical, degrees."""
    b = _rotate_y(s.q)
    return math.degrees(math.atan2(math.hypot(b[0], b[1]), b[2]))


def test_curved_follows_the_s_curve_with_the_blade_leaning_along_the_motion(loaded):
    act = [s for s in loaded["curved"].samples if s.active]
    assert act[0].p[0] == pytest.approx(-0.045) and act[-1].p[0] == pytest.approx(0.045)
    for s in act:
        assert s.p[1] == pytest.approx(0.012 * math.sin(2 * math.pi * s.p[0] / 0.09), abs=1e-6)
    leans = []
    for prev, s, nxt in zip(act, act[1:], act[2:]):
        b = _rotate_y(s.q)
        motion = (nxt.p[0] - prev.p[0], nxt.p[1] - prev.p[1])
        lean = _lean_deg(s)
        assert lean <= 10.0 + 1e-6
        if lean > 1.0:
            # the blade tips in the plane of the motion, forward (+) or back (-)
            cross = b[0] * motion[1] - b[1] * motion[0]
            dot = b[0] * motion[0] + b[1] * motion[1]
            assert abs(math.degrees(math.atan2(cross, dot))) % 180 < 3.0 or \
                abs(math.degrees(math.atan2(cross, dot))) % 180 > 177.0, s
            lean = math.copysign(lean, dot)
        leans.append(lean)
    assert max(leans) > 9.5 and min(leans) < -9.5


@pytest.mark.parametrize("name", [n for n in NAMES if n != "curved"])
def test_others_hold_the_blade_upright(loaded, name):
    assert all(_lean_deg(s) < 1e-4 for s in loaded[name].samples)


def test_zigzag_has_four_legs_at_plus_minus_30_degrees(loaded):
    act = [s.p[:2] for s in loaded["zigzag"].samples if s.active]
    assert len(_active_runs(loaded["zigzag"])) == 1
    headings = [math.degrees(math.atan2(b[1] - a[1], b[0] - a[0])) for a, b in zip(act, act[1:])]
    legs = [[headings[0], 1]]
    for h in headings[1:]:
        if abs(h - legs[-1][0]) < 0.01:
            legs[-1][1] += 1
        else:
            legs.append([h, 1])
    assert [round(h) for h, _ in legs] == [30, -30, 30, -30]
    for _, n in legs:
        assert n * 0.002 == pytest.approx(0.025, abs=0.002)  # each leg ~2.5 cm


def test_stop_and_go_stops_twice_and_lifts_once(loaded):
    samples = loaded["stop_and_go"].samples
    act = [s for s in samples if s.active]
    assert all(s.p[1] == 0.0 for s in act)
    assert act[-1].p[0] - act[0].p[0] == pytest.approx(0.06)
    # runs of identical (p, q, active) samples: the hand stopped
    runs, start = [], 0
    for i in range(1, len(samples) + 1):
        if i == len(samples) or (samples[i].p, samples[i].q, samples[i].active) != \
                (samples[start].p, samples[start].q, samples[start].active):
            if i - start > 1:
                runs.append((start, i))
            start = i
    stops = [(a, b) for a, b in runs if samples[a].active]
    assert len(stops) == 2
    for a, b in stops:
        assert samples[b - 1].t - samples[a].t == pytest.approx(0.3, abs=1e-5)
        assert 0 < a and b < len(samples) - 1  # mid-stroke
    # exactly one inactive run strictly inside: the lift, 0.2 s out of the tissue while the hand moves on
    gaps = [i for i in range(1, len(samples) - 1) if not samples[i].active]
    assert gaps and gaps == list(range(gaps[0], gaps[-1] + 1))
    before, after = samples[gaps[0] - 1], samples[gaps[-1] + 1]
    assert before.active and after.active
    assert after.t - before.t == pytest.approx(0.2, abs=1e-5)
    assert after.p[0] - before.p[0] > 0.005  # the tear has a gap
    assert stops[0][1] <= gaps[0] and gaps[-1] < stops[1][0]  # one stop in each piece of the tear
    assert len(_active_runs(loaded["stop_and_go"])) == 2


def test_long_is_one_continuous_tear_of_at_least_25_cm(loaded):
    g = loaded["long"]
    assert len(_active_runs(g)) == 1
    assert _travel(g) >= 0.25
