"""The offline demo: a curved, 2 mm wide incision across the built-in slab of skin, explained."""

from __future__ import annotations

import math
import platform
from pathlib import Path

import numpy as np

from lacero_protocol.gesture import Gesture, GestureSample, ToolSpec

from .mesh.tissue import TissueMesh

#: the scalpel held upright: R(q) turns the tool's +y (tip to handle) into the tissue's +z (up)
UPRIGHT = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))
BLADE_LENGTH = 0.02


def demo_gesture(rate_hz: float = 90.0, speed: float = 0.18, depth: float = 0.004) -> Gesture:
    """A gently curved stroke over the top of the default slab, 9 cm across (y = 0.012 sin(2 pi x / 0.09), about
    10.4 cm of path): a hand moving ``speed`` m/s along it, sampled at ``rate_hz`` (equal steps of path), the
    blade tip ``depth`` below the surface, lifted at both ends."""
    x = np.linspace(-0.045, 0.045, 4001)
    y = 0.012 * np.sin(2 * np.pi * x / 0.09)
    arc = np.r_[0.0, np.cumsum(np.hypot(np.diff(x), np.diff(y)))]
    n = int(round(arc[-1] / (speed / rate_hz))) + 1
    at = np.linspace(0.0, arc[-1], n)
    xs, ys = np.interp(at, arc, x), np.interp(at, arc, y)
    samples = [GestureSample(0.0, (-0.05, 0.0, 0.01), UPRIGHT, False, "scalpel")]
    for i in range(n):
        samples.append(GestureSample((i + 1) / rate_hz, (float(xs[i]), float(ys[i]), -depth), UPRIGHT, True,
                                     "scalpel"))
    samples.append(GestureSample((n + 1) / rate_hz, (0.05, 0.0, 0.01), UPRIGHT, False, "scalpel"))
    return Gesture(ToolSpec("scalpel", BLADE_LENGTH), tuple(samples))


def boundary_loops(face_vert: np.ndarray) -> tuple[int, int]:
    """(number of boundary edges, number of boundary loops) of a triangle mesh."""
    edges = np.sort(face_vert[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    border = uniq[count == 1]
    if len(border) == 0:
        return 0, 0
    parent = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in border:
        parent[find(a)] = find(b)
    return len(border), len({find(a) for a in border.ravel()})


def summarize_tear(report: dict, mesh: TissueMesh, gesture: Gesture, out: Path, seconds: float) -> str:
    _, faces, _, _ = mesh.compact()
    nborder, nloops = boundary_loops(faces)
    active = [s for s in gesture.samples if s.active]
    travel = sum(math.dist(a.p, b.p) for a, b in zip(active, active[1:]))
    speed = travel / max(active[-1].t - active[0].t, 1e-9)
    rate = (len(active) - 1) / max(active[-1].t - active[0].t, 1e-9)
    lines = [
        "Lacero offline tear demo",
        f"  tissue   built-in slab of skin, 12 x 8 x 1.5 cm, {report['vertices_in']} vertices, "
        f"{report['faces_in']} faces (closed surface)",
        f"  gesture  curved scalpel stroke, {travel * 100:.1f} cm at {speed * 100:.0f} cm/s sampled at {rate:.0f} Hz "
        f"({report['steps']} steps of ~{1000 * travel / max(report['steps'], 1):.1f} mm), "
        f"width {report['width'] * 1000:.1f} mm",
        f"  result   {report['faces_out']} faces, {report['vertices_out']} vertices; the tear is "
        f"{nloops} opening{'' if nloops == 1 else 's'} bounded by {nborder} edges; every other edge still has "
        "two faces",
        f"  timing   per step p50 {report['p50_ms']:.3f} ms, p99 {report['p99_ms']:.3f} ms, "
        f"max {report['max_ms']:.3f} ms (the paper: 10 ms average on a laptop CPU); "
        f"compile/cache load {report['cold_start_ms']:.0f} ms",
        f"  defects  {report['defects']} (chord walks that gave up; 0 is expected)",
        "  machine  " + " ".join(x for x in (platform.machine(), platform.processor(), "python",
                                             platform.python_version()) if x),
        f"  wrote    {out}  (open it in any mesh viewer: MeshLab, Blender, or an online OBJ viewer)",
        f"           {out.parent / 'offline_gesture.jsonl'} (the gesture), {out.parent / 'offline_report.json'} "
        f"(the full report)",
        f"  done in {seconds:.1f} s",
    ]
    return "\n".join(lines)
