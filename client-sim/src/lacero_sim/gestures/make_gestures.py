"""Generate the shipped gestures (scalpel, grabber and probe) for the built-in default tissue.

    python -m lacero_sim.gestures.make_gestures [--out DIR]

writes one ``NAME.jsonl`` per gesture in ``lacero_sim.gestures.ALL`` into DIR (default: the package
folder, so a plain run regenerates the shipped files byte-for-byte). The output is deterministic: only the
standard library and ``lacero_protocol`` are used, every coordinate is rounded to the 7 decimals that
``lacero_protocol.gesture.dumps`` writes, and sample ``i`` is at ``t = i / 90`` s.

The tissue is ``lacero_server.mesh.default_tissue.slab()``: x in [-0.06, 0.06], y in [-0.04, 0.04], top at
z = 0, bottom at z = -0.015. A stroke is a hand moving 18 cm/s sampled at 90 Hz (at most 2 mm between
consecutive samples), the blade tip 4 mm under the top and the 2 cm blade standing up through it
(``q = (sin 45°, 0, 0, cos 45°)`` turns the tool's +y, tip to handle, into +z). Every gesture starts with an
inactive sample 1 cm above its first cut point and ends with one 1 cm above its last, so the blade plunges
in and lifts out vertically. All tips stay inside x in [-0.05, 0.05], y in [-0.03, 0.03].
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from lacero_protocol.gesture import Gesture, GestureSample, ToolSpec, dumps

from . import ALL

RATE_HZ = 90.0
SPEED = 0.18  # m/s
STEP = SPEED / RATE_HZ  # 2 mm: the most a tip moves between two samples
DEPTH = 0.004  # the tip this far under the top surface (z = 0)
LIFT = 0.01  # an inactive (lifted) tip is this far above it
BLADE_LENGTH = 0.02
#: the scalpel held upright: R(q) turns the tool's +y (tip to handle) into the tissue's +z (up)
UPRIGHT = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))
#: the largest lean of the blade along the motion in ``curved``
MAX_LEAN = math.radians(10.0)
_DIGITS = 7  # what dumps writes

Point = tuple[float, float]  # (x, y) on the tissue's top


# -- small geometry -------------------------------------------------------------------------------------------


def _qmul(a, b):
    """Hamilton product a * b of quaternions in x, y, z, w order (apply b, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def leaning(direction: Point, angle: float):
    """The upright blade tipped by ``angle`` radians about the horizontal axis z x direction: a positive angle
    leans the handle forward, towards ``direction`` (the motion), a negative one back."""
    dx, dy = direction
    n = math.hypot(dx, dy)
    ax, ay = -dy / n, dx / n
    s, c = math.sin(angle / 2), math.cos(angle / 2)
    return _qmul((ax * s, ay * s, 0.0, c), UPRIGHT)


def _steps(length: float) -> int:
    """The fewest equal steps of at most STEP covering ``length``."""
    return max(1, math.ceil(length / STEP - 1e-9))


def line(a: Point, b: Point) -> list[Point]:
    """Points from a to b inclusive, equally spaced at most STEP apart."""
    n = _steps(math.dist(a, b))
    return [(a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(n + 1)]


def arc(center: Point, radius: float, start: float, stop: float) -> list[Point]:
    """Points on a circular arc from angle ``start`` to ``stop`` (radians, either way round) inclusive,
    equally spaced at most STEP apart along the arc."""
    n = _steps(radius * abs(stop - start))
    return [(center[0] + radius * math.cos(start + (stop - start) * k / n),
             center[1] + radius * math.sin(start + (stop - start) * k / n)) for k in range(n + 1)]


def join(*pieces: list[Point]) -> list[Point]:
    """Consecutive pieces of one path (each starting where the last ended) as one list of points."""
    out = list(pieces[0])
    for piece in pieces[1:]:
        assert math.dist(out[-1], piece[0]) < 1e-12, "pieces must join up"
        out.extend(piece[1:])
    return out


def graph_by_arc_length(f, df, x0: float, x1: float, dense: int = 20000) -> list[tuple[float, Point, float]]:
    """The graph y = f(x), x0 <= x <= x1, sampled at equal arc-length steps of at most STEP. Returns
    (x, (x, y), u) triples, u in [0, 1] the fraction of the arc length travelled; ``df`` is f'."""
    # cumulative arc length on a fine grid (trapezoidal rule on sqrt(1 + f'^2)), inverted by interpolation
    xs = [x0 + (x1 - x0) * i / dense for i in range(dense + 1)]
    speed = [math.sqrt(1.0 + df(x) ** 2) for x in xs]
    cum = [0.0]
    for i in range(dense):
        cum.append(cum[-1] + 0.5 * (speed[i] + speed[i + 1]) * (xs[i + 1] - xs[i]))
    total = cum[-1]
    n = _steps(total)
    out = []
    j = 0
    for k in range(n + 1):
        s = total * k / n
        while j < dense - 1 and cum[j + 1] < s:
            j += 1
        w = (s - cum[j]) / (cum[j + 1] - cum[j])
        x = x1 if k == n else xs[j] + (xs[j + 1] - xs[j]) * w
        out.append((x, (x, f(x)), k / n))
    return out


# -- building a gesture ---------------------------------------------------------------------------------------


def _clean(v: float) -> float:
    """v rounded as dumps will write it, with no negative zero."""
    return round(v, _DIGITS) + 0.0


class Track:
    """Samples of one scalpel gesture, appended in order; sample i gets t = i / RATE_HZ."""

    def __init__(self) -> None:
        self._samples: list[tuple[tuple[float, float, float], tuple[float, ...], bool]] = []

    def _add(self, xy: Point, z: float, q, active: bool) -> None:
        p = (_clean(xy[0]), _clean(xy[1]), _clean(z))
        self._samples.append((p, tuple(_clean(c) for c in q), active))

    def above(self, xy: Point, q=UPRIGHT) -> None:
        """One inactive sample with the tip LIFT above the surface at xy."""
        self._add(xy, LIFT, q, False)

    def cut(self, points: list[Point], qs=None) -> None:
        """Active samples, the tip DEPTH under the surface at each point (orientations ``qs``, or upright)."""
        for i, xy in enumerate(points):
            self._add(xy, -DEPTH, UPRIGHT if qs is None else qs[i], True)

    def hold(self, seconds: float) -> None:
        """The hand stops: repeat the last sample so it stays put for ``seconds``."""
        for _ in range(round(seconds * RATE_HZ)):
            self._samples.append(self._samples[-1])

    def gesture(self) -> Gesture:
        return Gesture(ToolSpec("scalpel", BLADE_LENGTH),
                       tuple(GestureSample(i / RATE_HZ, p, q, active, "scalpel")
                             for i, (p, q, active) in enumerate(self._samples)))


def _stroke(points: list[Point], qs=None) -> Gesture:
    """One continuous cut through ``points``: plunge in above the first, lift out above the last."""
    track = Track()
    track.above(points[0], UPRIGHT if qs is None else qs[0])
    track.cut(points, qs)
    track.above(points[-1], UPRIGHT if qs is None else qs[-1])
    return track.gesture()


# -- the gestures ---------------------------------------------------------------------------------------------


def straight() -> Gesture:
    """8 cm straight along x at y = 0: x from -0.04 to 0.04 in 2 mm steps."""
    return _stroke(line((-0.04, 0.0), (0.04, 0.0)))


def curved() -> Gesture:
    """An S-curve 9 cm long in x, y = 0.012 sin(2 pi x / 0.09), x from -0.045 to 0.045, sampled at equal
    arc-length steps (the hand's speed is along the path). The blade leans along the motion by
    10° sin(2 pi u), u the fraction of the path travelled: upright at the ends and in the middle, 10° forward
    a quarter of the way and 10° back three quarters of the way."""
    amp, wavelength = 0.012, 0.09
    k = 2 * math.pi / wavelength

    def f(x):
        return amp * math.sin(k * x)

    def df(x):
        return amp * k * math.cos(k * x)

    samples = graph_by_arc_length(f, df, -0.045, 0.045)
    points = [xy for _, xy, _ in samples]
    qs = [leaning((1.0, df(x)), MAX_LEAN * math.sin(2 * math.pi * u)) for x, _, u in samples]
    return _stroke(points, qs)


def zigzag() -> Gesture:
    """Four 2.5 cm legs alternating +30° and -30° to the x axis, one continuous tear with three sharp
    (120°) turns; every corner is a sample. x from about -0.0433 to 0.0433, y between -0.00625 and 0.00625."""
    leg = 0.025
    dx, dy = leg * math.cos(math.radians(30)), leg * math.sin(math.radians(30))
    x0, y0 = -2 * dx, -dy / 2
    corners = [(x0 + i * dx, y0 + (dy if i % 2 else 0.0)) for i in range(5)]
    return _stroke(join(*(line(a, b) for a, b in zip(corners, corners[1:]))))


def stop_and_go() -> Gesture:
    """A straight 6 cm stroke along x at y = 0, x from -0.03 to 0.03, in two cuts. The hand stops for 0.3 s
    (27 repeated, identical samples) at x = -0.014 and again at x = 0.018; between the cuts it lifts out at
    x = -0.002 and, 0.2 s later (17 inactive samples 1 cm above the surface, the hand drifting on), plunges
    back in at x = 0.010, so the tear has a 12 mm gap."""
    track = Track()
    track.above((-0.03, 0.0))
    track.cut(line((-0.03, 0.0), (-0.014, 0.0)))
    track.hold(0.3)
    track.cut(line((-0.014, 0.0), (-0.002, 0.0))[1:])
    gap = round(0.2 * RATE_HZ)  # sample intervals between the last cut before the lift and the first after
    for i in range(1, gap):
        track.above((-0.002 + 0.012 * i / gap, 0.0))
    track.cut(line((0.010, 0.0), (0.018, 0.0)))
    track.hold(0.3)
    track.cut(line((0.018, 0.0), (0.03, 0.0))[1:])
    track.above((0.03, 0.0))
    return track.gesture()


def long() -> Gesture:
    """One long continuous tear, 30.3 cm: a boustrophedon of three 8 cm passes along x (x from -0.04 to
    0.04) at y = -0.02, 0 and 0.02, joined by two U-turns of radius 1 cm reaching out to x = +-0.05."""
    r = 0.01
    points = join(
        line((-0.04, -0.02), (0.04, -0.02)),
        arc((0.04, -0.01), r, -math.pi / 2, math.pi / 2),
        line((0.04, 0.0), (-0.04, 0.0)),
        arc((-0.04, 0.01), r, 3 * math.pi / 2, math.pi / 2),
        line((-0.04, 0.02), (0.04, 0.02)),
    )
    return _stroke(points)


# -- grabber and probe gestures --------------------------------------------------------------------------------

GRAB_REACH = 0.005
PROBE_RADIUS = 0.008
LEVEL = (0.0, 0.0, 0.0, 1.0)  # grabber and probe orientation does not matter; they are held level


def _moves(a, b, seconds: float) -> list[tuple[float, float, float]]:
    """Positions from a to b (exclusive of a, inclusive of b) at 90 Hz over ``seconds``, eased in and out."""
    n = max(1, round(seconds * RATE_HZ))
    out = []
    for k in range(1, n + 1):
        u = 0.5 - 0.5 * math.cos(math.pi * k / n)
        out.append(tuple(a[i] + (b[i] - a[i]) * u for i in range(3)))
    return out


class ToolTrack:
    """Samples of a gesture mixing tools; sample i gets t = i / RATE_HZ."""

    def __init__(self, kind: str, blade_length: float | None = None, radius: float | None = None):
        self.spec = ToolSpec(kind, blade_length, radius=radius)
        self.samples: list[tuple] = []

    def add(self, tool: str, p, active: bool, q=LEVEL) -> None:
        self.samples.append((tool, tuple(_clean(c) for c in p), tuple(_clean(c) for c in q), active))

    def path(self, tool: str, a, b, seconds: float, active: bool = True) -> None:
        for p in _moves(a, b, seconds):
            self.add(tool, p, active)

    def wait(self, tool: str, p, seconds: float, active: bool) -> None:
        for _ in range(round(seconds * RATE_HZ)):
            self.add(tool, p, active)

    def gesture(self) -> Gesture:
        return Gesture(self.spec, tuple(GestureSample(i / RATE_HZ, p, q, active, tool)
                                        for i, (tool, p, q, active) in enumerate(self.samples)))


def grab() -> Gesture:
    """A grabber pinches the top surface at (0, 0.01), lifts it 1.5 cm while pulling it 1 cm along +x over
    0.5 s, holds 0.5 s, lets go, and waits 1.5 s (inactive samples) while the tissue springs back."""
    t = ToolTrack("grabber", radius=GRAB_REACH)
    start, top = (0.0, 0.01, 0.001), (0.01, 0.01, 0.016)
    t.add("grabber", (0.0, 0.01, 0.011), False)
    t.path("grabber", (0.0, 0.01, 0.011), start, 0.2, active=False)
    t.add("grabber", start, True)
    t.path("grabber", start, top, 0.5)
    t.wait("grabber", top, 0.5, True)
    t.wait("grabber", top, 1.5, False)
    return t.gesture()


def probe() -> Gesture:
    """A probe sphere of radius 8 mm comes down on the top at (-0.02, 0), presses 4 mm in, slides 4 cm along
    +x at 4 cm/s, lifts off, and waits 1.5 s while the tissue springs back."""
    t = ToolTrack("probe", radius=PROBE_RADIUS)
    r = PROBE_RADIUS
    above, pressed = (-0.02, 0.0, r + 0.01), (-0.02, 0.0, r - 0.004)
    t.add("probe", above, False)
    t.path("probe", above, pressed, 0.3)
    t.path("probe", pressed, (0.02, 0.0, r - 0.004), 1.0)
    t.path("probe", (0.02, 0.0, r - 0.004), (0.02, 0.0, r + 0.01), 0.3)
    t.wait("probe", (0.02, 0.0, r + 0.01), 1.5, False)
    return t.gesture()


def tear_and_grab() -> Gesture:
    """A 6 cm straight tear along x at y = 0, then a grabber pinches the +y lip at its middle and pulls it
    1 cm open along +y over 0.5 s, holds 0.3 s, lets go, and waits 1.5 s: the other lip stays."""
    cut = line((-0.03, 0.0), (0.03, 0.0))
    t = ToolTrack("scalpel", BLADE_LENGTH, radius=GRAB_REACH)
    t.add("scalpel", (cut[0][0], cut[0][1], LIFT), False, UPRIGHT)
    for x, y in cut:
        t.add("scalpel", (x, y, -DEPTH), True, UPRIGHT)
    t.add("scalpel", (cut[-1][0], cut[-1][1], LIFT), False, UPRIGHT)
    lip, pulled = (0.0, 0.002, 0.0005), (0.0, 0.012, 0.0005)
    t.path("grabber", (cut[-1][0], cut[-1][1], LIFT), (0.0, 0.002, LIFT), 0.3, active=False)
    t.path("grabber", (0.0, 0.002, LIFT), lip, 0.2, active=False)
    t.add("grabber", lip, True)
    t.path("grabber", lip, pulled, 0.5)
    t.wait("grabber", pulled, 0.3, True)
    t.wait("grabber", pulled, 1.5, False)
    return t.gesture()


BUILDERS = {"straight": straight, "curved": curved, "zigzag": zigzag, "stop_and_go": stop_and_go,
            "long": long, "grab": grab, "probe": probe, "tear_and_grab": tear_and_grab}
assert tuple(BUILDERS) == ALL, "BUILDERS and lacero_sim.gestures.ALL must list the same gestures"


def write_all(out: Path) -> list[Path]:
    """Write every gesture into ``out`` (created if missing); returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, build in BUILDERS.items():
        target = out / f"{name}.jsonl"
        target.write_bytes(dumps(build()).encode("utf-8"))  # bytes: "\n" line ends on every platform
        written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lacero_sim.gestures.make_gestures",
        description="Write the shipped gestures for the built-in default tissue (JSON Lines).")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent, metavar="DIR",
                        help="directory to write NAME.jsonl into (default: the lacero_sim.gestures package)")
    args = parser.parse_args(argv)
    for target in write_all(args.out):
        print(target)
    return 0


if __name__ == "__main__":
    sys.exit(main())
