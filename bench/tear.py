#!/usr/bin/env python
"""Tear-engine benchmark: per-step cost of the whole engine step on the bunny, the default slab, and a cold start.

What is timed is exactly what ``lacero_server.offline.tear_gesture`` times as ``step_ms``: one
``engine.step(sample_to_blade(sample, blade_length))`` per pair of consecutive active samples, which includes
the kernels, the reservation of slots and applying the change record to the mesh. Engine construction, mesh
copies and file I/O are outside it. Kernels are compiled (or loaded from numba's cache) by ``warm_up()`` before
anything is timed, and the script checks that no dispatcher gained a signature during the timed runs. Then,
as the tear and serve commands do, ``freeze_loaded()`` takes what is loaded out of the collector's full passes.

Cases (figures are compared as ratios within one run, since machines are noisy):

* bunny_3365, 2 mm steps (18 cm/s at 90 Hz), a vertical blade (tip y = 0.15, end y = 0.5) following
  x = -0.2 + 0.02 sin(20 z), z from -0.01 to 0.17 (the back, one layer), width 0 and width 0.004: p50/p99/max.
* bunny_3365, one 15 cm step along the same path (z from 0.005 to 0.155), on fresh copies.
* trimesh.intersections.slice_mesh_plane of the same bunny with the stroke's plane (x = -0.2), the yardstick.
* bunny_35k, the same 2 mm stroke.
* the default slab with the demo gesture (for information).
* cold start: warm_up() in fresh subprocesses (the project's numba cache, twice; and an empty private cache
  directory, twice, for a true compile figure).

Percentiles are nearest-rank. Writes bench/results/tear.json; the last line of stdout is the same JSON object.
Reference meshes are read from ``<repo>/../shared/models``; their cases are skipped (with a line saying so) when
that directory is absent.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import numpy as np  # noqa: E402

from lacero_protocol.gesture import Gesture, GestureSample, ToolSpec  # noqa: E402
from lacero_server.demo import boundary_loops, demo_gesture  # noqa: E402
from lacero_server.mesh.default_tissue import slab  # noqa: E402
from lacero_server.mesh.tissue import TissueMesh  # noqa: E402
from lacero_server.offline import sample_to_blade, tear_gesture  # noqa: E402
from lacero_server.tear.engine import TearEngine, timed_steps  # noqa: E402

RATE_HZ = 90.0
SPEED = 0.18  # m/s -> 2 mm per sample
STEP = SPEED / RATE_HZ
IDENTITY = (0.0, 0.0, 0.0, 1.0)  # R(q) turns the blade's +y (tip to end) into the mesh's +y (up)
TIP_Y = 0.15
BLADE_LENGTH = 0.35  # end at y = 0.5, outside the bunny
WIDTHS = (0.0, 0.004)
SLAB_WIDTH = 0.002  # the demo's default width (lacero-server demo --width)

TARGETS = {
    "bunny_3365_2mm_p99_ms": 0.25,
    "bunny_3365_15cm_p99_ms": 1.0,
    "ratio_2mm_p50_over_slice_p50": 0.1,
    "ratio_15cm_p50_over_slice_p50": 0.5,
    "bunny_35k_2mm_p99_ms": 1.0,
    "ratio_35k_p50_over_3365_p50": 2.0,
}

WARMUP_CMD = "from lacero_server.tear.warmup import warm_up; print(warm_up())"


# -- meshes and gestures -------------------------------------------------------------------------------------


class MeshSource:
    """A mesh read once; :meth:`fresh` makes an untouched TissueMesh copy for each repetition."""

    def __init__(self, name: str, pos, faces, corner=None):
        self.name = name
        self.pos = np.ascontiguousarray(pos, np.float64)
        self.faces = np.ascontiguousarray(faces, np.int64)
        self.corner = corner or {}

    @classmethod
    def from_file(cls, path: Path) -> "MeshSource":
        from lacero_server.mesh.io import load_mesh

        m = load_mesh(path).mesh
        alive = m.alive_faces()
        corner = {k: v[alive].copy() for k, v in m.corner_attr.items()}
        return cls(path.stem, m.vertex_pos[: m.vertex_count].copy(), m.face_vert[alive].copy(), corner)

    def fresh(self) -> TissueMesh:
        return TissueMesh(self.pos, self.faces, {k: v.copy() for k, v in self.corner.items()})


def path_x(z: float) -> float:
    return -0.2 + 0.02 * math.sin(20.0 * z)


def bunny_stroke(z0: float, z1: float, n: int) -> Gesture:
    """n active samples with the blade tip on the back path, z evenly from z0 to z1, at 90 Hz."""
    samples = []
    for i in range(n):
        z = z0 + (z1 - z0) * i / (n - 1)
        samples.append(GestureSample(i / RATE_HZ, (path_x(z), TIP_Y, z), IDENTITY, True, "scalpel"))
    return Gesture(ToolSpec("scalpel", BLADE_LENGTH), tuple(samples))


def stroke_2mm() -> Gesture:
    # at x = -0.2 the back's surface is one layer for z in about [-0.014, 0.18]; below -0.05 the blade meets
    # an ear, and between there is no surface above the tip
    z0, z1 = -0.01, 0.17
    return bunny_stroke(z0, z1, int(round((z1 - z0) / STEP)) + 1)


def stroke_15cm() -> Gesture:
    return bunny_stroke(0.005, 0.155, 2)


def tip_travel(g: Gesture) -> list[float]:
    act = [s for s in g.samples if s.active]
    return [math.dist(a.p, b.p) for a, b in zip(act, act[1:])]


# -- timing -------------------------------------------------------------------------------------------------


def new_timing() -> dict:
    return {"ms": [], "per_rep": [], "reports": []}


def timed_run(t: dict, src: MeshSource, gesture: Gesture, width: float, reps: int = 1) -> dict:
    """tear_gesture on ``reps`` fresh copies, appended to ``t``: step times concatenated, and per repetition."""
    for _ in range(reps):
        mesh = src.fresh()
        gc.collect()
        _, rep = tear_gesture(mesh, gesture, width)
        t["ms"].extend(rep["step_ms"])
        t["per_rep"].append(rep["step_ms"])
        t["reports"].append(rep)
    return t


def blades(gesture: Gesture) -> list:
    """The gesture's samples as BladeSamples, converted up front (for the engine-only timing)."""
    return [sample_to_blade(s, gesture.tool.blade_length) for s in gesture.samples]


def timed_engine_only(t: dict, src: MeshSource, samples: list, width: float, reps: int = 1) -> dict:
    """lacero_server.tear.engine.timed_steps: engine.step(BladeSample) alone, the pose-to-blade conversion
    (sample_to_blade) done before the clock starts. Appended to ``t`` like :func:`timed_run`."""
    for _ in range(reps):
        mesh = src.fresh()
        gc.collect()  # before building the engine, as timed_run does before tear_gesture builds its own
        engine = TearEngine(mesh, width=width)
        ms = timed_steps(engine, samples)
        t["ms"].extend(ms)
        t["per_rep"].append(ms)
        t["reports"].append({"defects": engine.defects})
    return t


def diagnose(src: MeshSource, gesture: Gesture, width: float) -> dict:
    """One instrumented pass, the same loop as tear_gesture, keeping each step's change record size, and the
    mesh's boundary / manifold state before and after."""
    mesh = src.fresh()
    engine = TearEngine(mesh, width=width)
    L = gesture.tool.blade_length
    steps = []
    prev_active = False
    prev_hits = 0
    for s in gesture.samples:
        tip, end = sample_to_blade(s, L).tip, sample_to_blade(s, L).end
        hits = segment_hits(src.pos, src.faces, tip, end)  # the blade against the untorn surface
        d0 = engine.defects
        t0 = time.perf_counter()
        res = engine.step(sample_to_blade(s, L))
        dt = (time.perf_counter() - t0) * 1e3
        if s.active and prev_active:
            r = res.record
            steps.append({"z": round(s.p[2], 4), "ms": round(dt, 4), "removed": int(len(r.face_removed)),
                          "added": int(len(r.face_ids)), "new_vertices": int(len(r.vertex_ids)),
                          "defects": int(engine.defects - d0), "blade_crossings": [prev_hits, hits]})
        prev_active = s.active
        prev_hits = hits
    return {"steps": steps, "before": topology(src.faces), "after": topology(mesh.face_vert[mesh.alive_faces()]),
            "defects": int(engine.defects)}


def segment_hits(pos, faces, a, b) -> int:
    """How many triangles of (pos, faces) the segment a-b crosses (Moller-Trumbore, vectorised)."""
    tri = pos[faces]
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d = b - a
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    sv = a - v0
    u = inv * np.einsum("ij,ij->i", sv, h)
    q = np.cross(sv, e1)
    v = inv * (q @ d)
    t = inv * np.einsum("ij,ij->i", e2, q)
    return int((ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)).sum())


def topology(faces) -> dict:
    faces = np.asarray(faces)
    nb, nl = boundary_loops(faces)
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    return {"faces": int(len(faces)), "boundary_edges": int(nb), "boundary_loops": int(nl),
            "nonmanifold_edges": int((count > 2).sum())}


def stroke_case(src: MeshSource, gesture: Gesture, width: float, t: dict) -> dict:
    reps = len(t["per_rep"])
    d = diagnose(src, gesture, width)
    s = common.summary(t["ms"])
    per = np.array(t["per_rep"])  # reps x steps
    steps = d["steps"]
    # steps slow in every repetition are the engine's doing; a one-off slow step is the machine's
    p50 = s["p50_ms"]
    slow_idx = np.argsort(-per.max(axis=0))[:3]
    slowest = []
    for i in slow_idx:
        info = dict(steps[i]) if i < len(steps) else {}
        info.pop("ms", None)
        slowest.append({"step": int(i), "max_ms": round(float(per[:, i].max()), 4),
                        "median_ms": round(float(np.median(per[:, i])), 4), **info})
    systematic = [int(i) for i in np.flatnonzero(per.min(axis=0) > 4.0 * max(p50, 1e-6))]
    changed = np.array([st["removed"] + st["added"] > 0 for st in steps], bool)
    no_tear = [st["z"] for st, c in zip(steps, changed) if not c]
    # a step that changed nothing although the blade crossed the untorn surface at its start or end is suspect
    suspect = [st["z"] for st, c in zip(steps, changed) if not c and max(st["blade_crossings"]) > 0]
    travel = tip_travel(gesture)
    rep0 = t["reports"][0]
    # where along the stroke the blade crosses the untorn surface, and how often: [[z from, z to, crossings]]
    profile = []
    for st in steps:
        n = st["blade_crossings"][1]
        if profile and profile[-1][2] == n:
            profile[-1][1] = st["z"]
        else:
            profile.append([st["z"], st["z"], n])
    return {
        **s,
        "width": width,
        "reps": reps,
        "steps_per_rep": rep0["steps"],
        "tip_travel_mm_mean": round(1e3 * float(np.mean(travel)), 3),
        "tip_travel_mm_max": round(1e3 * float(np.max(travel)), 3),
        "defects_per_rep": [r["defects"] for r in t["reports"]],
        "faces_in": rep0["faces_in"],
        "faces_out_per_rep": sorted({r["faces_out"] for r in t["reports"]}),
        "tearing_steps_only": common.summary(per[:, changed].ravel().tolist()),
        "no_change_steps_only": common.summary(per[:, ~changed].ravel().tolist()),
        "blade_crossings_along_stroke": profile,
        "steps_without_change": len(no_tear),
        "steps_without_change_but_blade_crossing_surface": suspect,
        "steps_without_change_z": no_tear if len(no_tear) <= 12 else no_tear[:6] + ["..."] + no_tear[-6:],
        "faces_changed_per_step_mean": round(float(np.mean([st["removed"] + st["added"] for st in steps])), 1)
        if steps else 0.0,
        "slowest_steps": slowest,
        "systematically_slow_steps": systematic,
        "topology_before": d["before"],
        "topology_after": d["after"],
    }


def single_step_case(src: MeshSource, gesture: Gesture, width: float, t: dict) -> dict:
    reps = len(t["per_rep"])
    d = diagnose(src, gesture, width)
    st = d["steps"][0] if d["steps"] else {}
    return {
        **common.summary(t["ms"]),
        "width": width,
        "reps": reps,
        "tip_travel_mm": round(1e3 * tip_travel(gesture)[0], 2),
        "faces_removed": st.get("removed"),
        "faces_added": st.get("added"),
        "new_vertices": st.get("new_vertices"),
        "defects_per_rep": sorted({r["defects"] for r in t["reports"]}),
        "topology_before": d["before"],
        "topology_after": d["after"],
    }


def _slice_without_cap(mesh, plane_normal, plane_origin):
    """What slice_mesh_plane(mesh, n, o) does with cap=False and no UVs, step for step (trimesh 4.x/5.x):
    copy, slice_faces_plane, a new Trimesh with process=False. Used only when slice_mesh_plane cannot run
    because its unconditional ``from .path import polygons`` needs shapely."""
    import trimesh
    from trimesh.intersections import slice_faces_plane

    vertices, faces, _ = slice_faces_plane(vertices=mesh.vertices.copy(), faces=mesh.faces.copy(), uv=None,
                                           plane_normal=np.asarray(plane_normal, np.float64),
                                           plane_origin=np.asarray(plane_origin, np.float64), face_index=None)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


class SliceBench:
    """trimesh's whole-mesh plane cut of the same mesh, the stroke's plane (normal +x through x = -0.2)."""

    def __init__(self, src: MeshSource):
        import trimesh
        from trimesh.intersections import slice_mesh_plane

        self.src = src
        self.normal, self.origin = np.array([1.0, 0.0, 0.0]), np.array([-0.2, 0.0, 0.0])
        self.tm = trimesh.Trimesh(src.pos.copy(), src.faces.copy(), process=False)
        self.fn, self.fn_name, self.why = slice_mesh_plane, "trimesh.intersections.slice_mesh_plane", None
        try:
            out = slice_mesh_plane(self.tm, self.normal, self.origin)  # first call untimed (imports, caches)
        except ImportError as exc:
            self.fn = _slice_without_cap
            self.fn_name = "slice_faces_plane + Trimesh(process=False) (slice_mesh_plane's own body)"
            self.why = f"slice_mesh_plane raised {type(exc).__name__}: {exc}"
            print(f"note: {self.why}; timing its cap=False body instead")
            out = self.fn(self.tm, self.normal, self.origin)
        self.result_faces = int(len(out.faces))
        self.same, self.fresh = [], []
        self.version = trimesh.__version__

    def run(self, n: int) -> None:
        import trimesh

        for _ in range(n):
            t0 = time.perf_counter()
            self.fn(self.tm, self.normal, self.origin)
            self.same.append((time.perf_counter() - t0) * 1e3)
        for _ in range(n):
            m = trimesh.Trimesh(self.src.pos.copy(), self.src.faces.copy(), process=False)
            t0 = time.perf_counter()
            self.fn(m, self.normal, self.origin)
            self.fresh.append((time.perf_counter() - t0) * 1e3)

    def result(self) -> dict:
        return {"function": self.fn_name, "fallback_reason": self.why, "plane": "normal (1,0,0) through x=-0.2",
                "same_mesh": common.summary(self.same), "fresh_mesh": common.summary(self.fresh),
                "result_faces": self.result_faces, "trimesh": self.version}


# -- cold start ----------------------------------------------------------------------------------------------


def _cache_state(directory: Path) -> dict:
    if not directory.is_dir():
        return {}
    return {p.name: p.stat().st_mtime_ns for p in directory.iterdir() if p.suffix in (".nbi", ".nbc")}


def _warm_up_subprocess(env=None) -> dict:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", WARMUP_CMD], capture_output=True, text=True, env=env, timeout=1800)
    wall = (time.perf_counter() - t0) * 1e3
    if r.returncode != 0:
        raise RuntimeError(f"warm_up subprocess failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
    return {"warm_up_ms": round(float(r.stdout.strip().splitlines()[-1]), 1), "process_wall_ms": round(wall, 1)}


def cold_start_case(isolated: bool) -> dict:
    import lacero_server.tear as tear_pkg

    cache = Path(tear_pkg.__file__).parent / "__pycache__"
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    before = _cache_state(cache)
    first = _warm_up_subprocess(env)
    after = _cache_state(cache)
    second = _warm_up_subprocess(env)
    written = sorted(k for k in after if before.get(k) != after[k])
    res = {
        "project_cache_dir": str(cache),
        "first": first,
        "second_cached": second,
        "first_compiled": bool(written) if after else None,  # None: cache not where we looked
        "cache_files_written_by_first": len(written),
    }
    if isolated:
        with tempfile.TemporaryDirectory(prefix="lacero-numba-") as d:
            env2 = dict(env, NUMBA_CACHE_DIR=d)
            c1 = _warm_up_subprocess(env2)
            c2 = _warm_up_subprocess(env2)
        res["empty_cache_compile"] = c1
        res["empty_cache_then_cached"] = c2
    return res


# -- report -------------------------------------------------------------------------------------------------


def fmt(x, unit="ms", digits=3):
    return "n/a" if x is None else (f"{x:.{digits}f} {unit}".rstrip() if unit else f"{x:.{digits}f}")


def build_table(res: dict) -> tuple[list, dict]:
    rows, checks = [], {}

    def add(figure, value, target, unit="ms", key=None, info=False):
        if info or target is None:
            rows.append((figure, fmt(value, unit), "-", "info"))
            return
        v = common.verdict(value, target)
        rows.append((figure, fmt(value, unit), f"<= {target:g} {unit}".rstrip(), v))
        if key:
            checks[key] = {"value": value, "target": target, "result": v}

    b = res.get("bunny_3365")
    if b:
        for w in WIDTHS:
            c = b[f"stroke_2mm_w{w:g}"]
            tag = f"w={w:g}"
            add(f"bunny_3365 2 mm step p50 ({tag})", c["p50_ms"], None)
            add(f"bunny_3365 2 mm step p99 ({tag})", c["p99_ms"], TARGETS["bunny_3365_2mm_p99_ms"],
                key=f"bunny_3365_2mm_p99_ms_w{w:g}")
            add(f"bunny_3365 2 mm step max ({tag})", c["max_ms"], None)
            e = c["engine_step_only"]
            rows.append((f"bunny_3365 2 mm step p50 / p99, engine.step only, blade precomputed ({tag})",
                         f"{e['p50_ms']:.3f} / {e['p99_ms']:.3f} ms", "-", "info"))
            t, z = c["tearing_steps_only"], c["no_change_steps_only"]
            rows.append((f"bunny_3365 2 mm step p50 / p99, tearing steps only ({tag})",
                         f"{t['p50_ms']:.3f} / {t['p99_ms']:.3f} ms", "-", "info"))
            rows.append((f"bunny_3365 2 mm step p50, steps that change nothing ({tag}, {c['steps_without_change']} "
                         f"of {c['steps_per_rep']})", fmt(z["p50_ms"]), "-", "info"))
        for w in WIDTHS:
            c = b[f"step_15cm_w{w:g}"]
            tag = f"w={w:g}"
            add(f"bunny_3365 15 cm step p50 ({tag})", c["p50_ms"], None)
            if w == 0.0:
                add(f"bunny_3365 15 cm step p99 ({tag})", c["p99_ms"], TARGETS["bunny_3365_15cm_p99_ms"],
                    key="bunny_3365_15cm_p99_ms")
            else:
                add(f"bunny_3365 15 cm step p99 ({tag})", c["p99_ms"], None)
            e = c["engine_step_only"]
            rows.append((f"bunny_3365 15 cm step p50 / p99, engine.step only ({tag})",
                         f"{e['p50_ms']:.3f} / {e['p99_ms']:.3f} ms", "-", "info"))
        s = b["trimesh_slice"]["same_mesh"]["p50_ms"]
        label = "slice_mesh_plane" if not b["trimesh_slice"]["fallback_reason"] else "slice (cap=False body)"
        add(f"trimesh {label} p50 (bunny_3365, x=-0.2)", s, None)
        r = res["ratios"]
        add("ratio 2 mm p50 / slice p50 (w=0)", r["2mm_over_slice_w0"], TARGETS["ratio_2mm_p50_over_slice_p50"],
            unit="", key="ratio_2mm_p50_over_slice_p50")
        add("ratio 2 mm p50 / slice p50 (w=0.004)", r["2mm_over_slice_w0.004"], None, unit="")
        add("ratio 15 cm p50 / slice p50 (w=0)", r["15cm_over_slice_w0"], TARGETS["ratio_15cm_p50_over_slice_p50"],
            unit="", key="ratio_15cm_p50_over_slice_p50")
        add("ratio 15 cm p50 / slice p50 (w=0.004)", r["15cm_over_slice_w0.004"], None, unit="")
    k = res.get("bunny_35k")
    if k:
        for w in WIDTHS:
            c = k[f"stroke_2mm_w{w:g}"]
            tag = f"w={w:g}"
            add(f"bunny_35k 2 mm step p50 ({tag})", c["p50_ms"], None)
            add(f"bunny_35k 2 mm step p99 ({tag})", c["p99_ms"], TARGETS["bunny_35k_2mm_p99_ms"],
                key=f"bunny_35k_2mm_p99_ms_w{w:g}")
            e = c["engine_step_only"]
            rows.append((f"bunny_35k 2 mm step p50 / p99, engine.step only ({tag})",
                         f"{e['p50_ms']:.3f} / {e['p99_ms']:.3f} ms", "-", "info"))
        if b:
            for w in WIDTHS:
                val = res["ratios"].get(f"35k_over_3365_w{w:g}")
                add(f"ratio p50 35k / p50 3365 (w={w:g})", val, TARGETS["ratio_35k_p50_over_3365_p50"], unit="",
                    key=f"ratio_35k_p50_over_3365_p50_w{w:g}")
    sl = res["slab_demo"]
    add(f"slab demo gesture p50 (w={SLAB_WIDTH:g})", sl["p50_ms"], None)
    add(f"slab demo gesture p99 (w={SLAB_WIDTH:g})", sl["p99_ms"], None)
    cs = res.get("cold_start")
    if cs:
        how = {True: "compiled, cache written", False: "loaded from numba cache", None: "cache not found"}
        add(f"cold start warm_up(), 1st subprocess ({how[cs['first_compiled']]})",
            cs["first"]["warm_up_ms"], None, info=True)
        add("cold start warm_up(), 2nd subprocess (cached)", cs["second_cached"]["warm_up_ms"], None, info=True)
        if "empty_cache_compile" in cs:
            add("cold start warm_up(), empty private NUMBA_CACHE_DIR (full compile)",
                cs["empty_cache_compile"]["warm_up_ms"], None, info=True)
            add("cold start warm_up(), same private cache, next run (cached)",
                cs["empty_cache_then_cached"]["warm_up_ms"], None, info=True)
    add("in-process warm_up()", res["in_process_warm_up_ms"], None, info=True)
    return rows, checks


def notes(res: dict) -> list[str]:
    out = []
    if res["compiles_during_timing"]:
        out.append(f"WARNING: {res['compiles_during_timing']} numba signature(s) were compiled during the timed "
                   "runs; some timings include JIT compilation")
    for mesh in ("bunny_3365", "bunny_35k"):
        m = res.get(mesh)
        if not m:
            continue
        for key, c in m.items():
            if not isinstance(c, dict) or "p50_ms" not in c:
                continue
            d = c.get("defects_per_rep")
            if d and max(d) > 0:
                out.append(f"{mesh} {key}: defects > 0 in the report: {d}")
            if c.get("steps_without_change"):
                sus = c["steps_without_change_but_blade_crossing_surface"]
                why = (f"{len(sus)} of them with the blade crossing the untorn surface: z = {sus}" if sus else
                       "in all of them the blade is clear of the untorn surface at both ends, so nothing to tear")
                out.append(f"{mesh} {key}: {c['steps_without_change']} of {c['steps_per_rep']} steps changed "
                           f"nothing (z = {c['steps_without_change_z']}); {why}")
            if c.get("systematically_slow_steps"):
                out.append(f"{mesh} {key}: steps slow (> 4x p50) in every repetition: "
                           f"{c['systematically_slow_steps']}")
            if c.get("slowest_steps") and c["max_ms"] > 4.0 * max(c["p50_ms"], 1e-6):
                out.append(f"{mesh} {key}: max {c['max_ms']} ms is {c['max_ms'] / c['p50_ms']:.1f}x p50; slowest "
                           f"{c['slowest_steps'][0]}")
            if "faces_removed" in c and not c["faces_removed"]:
                out.append(f"{mesh} {key}: the single step removed no faces (no tear)")
            tb, ta = c.get("topology_before"), c.get("topology_after")
            if tb and ta and ta["nonmanifold_edges"] > tb["nonmanifold_edges"]:
                out.append(f"{mesh} {key}: non-manifold edges {tb['nonmanifold_edges']} -> {ta['nonmanifold_edges']}")
    b = res.get("bunny_3365", {}).get("stroke_2mm_w0")
    if b:
        out.append(f"bunny_3365 2 mm stroke, where the blade (y 0.15..0.5) crosses the untorn surface "
                   f"[z from, z to, crossings]: {b['blade_crossings_along_stroke']}")
        d = b["p50_ms"] - b["engine_step_only"]["p50_ms"]
        out.append(f"bunny_3365 2 mm stroke (w=0): tear_gesture's step_ms p50 is {d:.3f} ms above engine.step "
                   f"alone ({b['p50_ms']:.3f} vs {b['engine_step_only']['p50_ms']:.3f} ms, the blades precomputed "
                   f"and timed right after); sample_to_blade (pose to blade segment), which tear_gesture times "
                   f"inside the step, takes {res.get('sample_to_blade_us', 0.0):.1f} us of that when timed alone")
    sl = res.get("bunny_3365", {}).get("trimesh_slice")
    if sl and sl.get("fallback_reason"):
        out.append(f"trimesh slice: {sl['fallback_reason']} (shapely is not in uv.lock); timed {sl['function']}")
    d = res["slab_demo"].get("defects", 0)
    if d:
        out.append(f"slab demo: defects = {d}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=5, help="repetitions of each stroke on fresh copies (default 5)")
    ap.add_argument("--single-reps", type=int, default=100, help="repetitions of the 15 cm step (default 100)")
    ap.add_argument("--slice-runs", type=int, default=30, help="runs of trimesh slice_mesh_plane (default 30)")
    ap.add_argument("--no-compile", action="store_true",
                    help="skip the cold-start compile into an empty private numba cache (3-4 minutes on a 2-core VM)")
    ap.add_argument("--no-cold-start", action="store_true", help="skip every cold-start subprocess")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    mach = common.machine()
    common.print_machine(mach)
    common.flush()
    res: dict = {"bench": "tear", "machine": mach, "percentiles": "nearest-rank",
                 "timed": "engine.step(sample_to_blade(...)) incl. applying the change record "
                          "(lacero_server.offline.tear_gesture step_ms)"}

    # cold start first, in subprocesses, before this process loads anything into the cache
    if not args.no_cold_start:
        res["cold_start"] = cold_start_case(isolated=not args.no_compile)

    from lacero_server.tear.warmup import freeze_loaded, warm_up

    res["in_process_warm_up_ms"] = round(warm_up(), 1)
    sig0 = common.dispatcher_signatures()

    models = common.MODELS
    skipped = []
    sources = {}
    for name in ("bunny_3365", "bunny_35k"):
        p = models / f"{name}.obj"
        if p.is_file():
            sources[name] = MeshSource.from_file(p)
        else:
            skipped.append(name)
    if not models.is_dir():
        print(f"skipped: ../shared/models not found ({models}); bunny_3365, bunny_35k and the trimesh slice "
              "are not measured")
    else:
        for name in skipped:
            print(f"skipped: {models / (name + '.obj')} not found")
    res["skipped"] = skipped

    g2 = stroke_2mm()
    g15 = stroke_15cm()
    # an untimed pass over every case: any signature not covered by warm_up() gets compiled here
    for src in sources.values():
        for w in WIDTHS:
            tear_gesture(src.fresh(), g2, w)
            tear_gesture(src.fresh(), g15, w)
    pos, faces = slab()
    slab_src = MeshSource("slab", pos, faces)
    tear_gesture(slab_src.fresh(), demo_gesture(), SLAB_WIDTH)
    res["signatures_compiled_after_warm_up"] = common.dispatcher_signatures() - sig0
    sig1 = common.dispatcher_signatures()
    freeze_loaded()  # as the tear and serve commands do before their first request

    # Every case is measured in rounds, one repetition of each per round, so that a change in the machine's
    # load during the run hits all of them alike and the ratios between them stay meaningful.
    strokes = {(name, w): new_timing() for name in sources for w in WIDTHS}
    singles = {w: new_timing() for w in WIDTHS} if "bunny_3365" in sources else {}
    strokes_eng = {key: new_timing() for key in strokes}
    singles_eng = {w: new_timing() for w in singles}
    b2, b15 = blades(g2), blades(g15)
    slicer = SliceBench(sources["bunny_3365"]) if "bunny_3365" in sources else None
    slab_t = new_timing()
    reps = max(1, args.reps)
    per_round_single = math.ceil(args.single_reps / reps)
    per_round_slice = math.ceil(args.slice_runs / reps)
    for _ in range(reps):
        for (name, w), t in strokes.items():
            timed_run(t, sources[name], g2, w)
            timed_engine_only(strokes_eng[(name, w)], sources[name], b2, w)
        for w, t in singles.items():
            timed_run(t, sources["bunny_3365"], g15, w, per_round_single)
            timed_engine_only(singles_eng[w], sources["bunny_3365"], b15, w, per_round_single)
        if slicer:
            slicer.run(per_round_slice)
        timed_run(slab_t, slab_src, demo_gesture(), SLAB_WIDTH)
    res["compiles_during_timing"] = common.dispatcher_signatures() - sig1
    # what tear_gesture does per sample before engine.step: the pose to a blade segment, timed alone
    t0 = time.perf_counter()
    for _ in range(20):
        for s in g2.samples:
            sample_to_blade(s, g2.tool.blade_length)
    res["sample_to_blade_us"] = round((time.perf_counter() - t0) / (20 * len(g2.samples)) * 1e6, 2)

    for name in sources:
        src = sources[name]
        m = {"vertices": int(len(src.pos)), "faces": int(len(src.faces))}
        for w in WIDTHS:
            m[f"stroke_2mm_w{w:g}"] = stroke_case(src, g2, w, strokes[(name, w)])
            m[f"stroke_2mm_w{w:g}"]["engine_step_only"] = common.summary(strokes_eng[(name, w)]["ms"])
        if name == "bunny_3365":
            for w in WIDTHS:
                m[f"step_15cm_w{w:g}"] = single_step_case(src, g15, w, singles[w])
                m[f"step_15cm_w{w:g}"]["engine_step_only"] = common.summary(singles_eng[w]["ms"])
            m["trimesh_slice"] = slicer.result()
        res[name] = m

    t = slab_t
    res["slab_demo"] = {**common.summary(t["ms"]), "width": SLAB_WIDTH, "reps": reps,
                        "steps_per_rep": t["reports"][0]["steps"], "defects": max(r["defects"] for r in t["reports"]),
                        "faces_in": t["reports"][0]["faces_in"], "faces_out": t["reports"][0]["faces_out"]}

    ratios = {}
    if "bunny_3365" in res:
        b = res["bunny_3365"]
        sp = b["trimesh_slice"]["same_mesh"]["p50_ms"]
        for w in WIDTHS:
            ratios[f"2mm_over_slice_w{w:g}"] = round(b[f"stroke_2mm_w{w:g}"]["p50_ms"] / sp, 4)
            ratios[f"15cm_over_slice_w{w:g}"] = round(b[f"step_15cm_w{w:g}"]["p50_ms"] / sp, 4)
        if "bunny_35k" in res:
            for w in WIDTHS:
                ratios[f"35k_over_3365_w{w:g}"] = round(
                    res["bunny_35k"][f"stroke_2mm_w{w:g}"]["p50_ms"] / b[f"stroke_2mm_w{w:g}"]["p50_ms"], 3)
    res["ratios"] = ratios

    rows, checks = build_table(res)
    res["checks"] = checks
    res["notes"] = notes(res)
    res["all_targets_met"] = all(c["result"] == "PASS" for c in checks.values()) if checks else None
    res["bench_seconds"] = round(time.perf_counter() - t_start, 1)

    return common.finish("tear", res, rows)


if __name__ == "__main__":
    sys.exit(main())
