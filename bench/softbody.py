#!/usr/bin/env python
"""Soft-body benchmark: particle decomposition, the particle-map update per tear step, the physics step with
the vertex blend, and the size of the frames a pulled tissue sends.

Every figure that has a peer is timed in the same run as the peer, interleaved with it (run by run, or step by
step), so a change in the machine's load hits both alike and the ratio stays meaningful. Kernels are compiled
(or loaded from numba's cache) by ``warm_up()`` and an untimed pass of every case before anything is timed, and
the script checks that no dispatcher gained a signature during the timed runs. Percentiles are nearest-rank.

Cases:

1. Decomposition. ``particles.decompose(pos, use, d)`` with ``pos = mesh.vertex_pos[:vertex_count]`` of
   ``load_mesh`` and ``use = referenced_vertices(...) > 0`` (both made before the clock starts), on bunny_3365
   (d = 0.1; d = 0.05 for information) and bunny_35k (d = 0.1 and 0.05); median of ``--runs`` runs after 3
   warm-up runs. Peer: greedy ball-query clustering with scipy's cKDTree: per run the tree is built once over
   ``pos[use]``, then the first vertex (in order) not yet covered seeds ``query_ball_point(pos[seed], d)`` and
   every vertex returned becomes covered (the next uncovered vertex is found with a short-circuiting numpy
   ``argmin`` over the covered flags, not a Python loop over vertices, so the peer is not slowed by the
   interpreter). Timed: tree build + queries + the seed search. The peer's particle count and seeds are checked
   against the decomposition's.
2. Particle-map update per tear step, bunny_3365 (default d, 0.1). A fresh mesh (a copy of the loaded one),
   ``TearEngine(mesh, width=0)`` and ``SoftBody(mesh)`` per repetition; strokes with the blade vertical
   (q = identity, blade 0.3 long, tip at y = -0.05, end at y = 0.25, so it crosses the back's surface from
   inside the body) across the bunny along z from -0.15 to 0.2 at x = -0.05, 0.05, 0.15, in 2 mm steps, one
   stroke per key. After every non-empty ``engine.step`` the script calls ``soft.after_tear(step)`` exactly as
   ``Session.handle_pose`` does, and times that call alone; the same step's ``engine.step`` is timed too (the
   ratio's peer). One more pass, with timers wrapped around ``kernels.tear_update`` and
   ``SoftBody._rebuild_pairs``, splits after_tear into the kernel, the coupling-pair rebuild and the rest (for
   information only; the table's after_tear figures come from the unwrapped runs).
3. Physics step. ``SoftBody.step(1/90, tools, spheres)`` with a grabber holding the surface vertex nearest to
   (0.1, 0.104, 0.05) (the top of the back) and dragging it up and down by 5 cm (1 - cos, period 2 s) for 5 s;
   ``spheres`` is what the session passes with no probe or collider, an empty (0, 4) array. bunny_3365 at
   d = 0.1 (78 particles), bunny_35k at d = 0.05. Peer, timed after every step on the same state: a plain numpy
   vertex blend, ``rest + sum_k w[v, k] (p_pos - p_rest)[part[v, k]]`` over the used columns, written to a
   separate buffer and checked against the positions the step wrote. ``kernels.blend`` alone is timed too.
4. Frames. bunny_3365 with the session's defaults: ``FrameEncoder(lo, hi, positions)`` with lo/hi the
   mesh's bounding box, and per 90 Hz step ``soft.step``, ``encoder.encode(...)`` and, when it returns
   content, a ``lacero_protocol.messages.Frame`` built as ``Session._send_frame`` builds it (digest kept up to
   date from the frames' changes), measured as ``len(frame.encode())``. Timeline: 0.5 s at rest; grab the
   vertex of case 3 and pull it 5 cm up over 1 s; hold 0.5 s; release and let it settle with the session's
   sleep rule (up to 3 s; then, as ``Session._tick`` does with no collider, ``settle(1e-3 size, sleep speed)``
   and the final float32 frame); then 1 s more of steps. Peer: the same
   frames with every vertex as float32 (12 B position + 4 B id), as an encoded Frame with the same envelope.

Writes bench/results/softbody.json; the last line of stdout is the same JSON object. Reference meshes are read
from ``<repo>/../shared/models``; a case whose mesh is absent is skipped with a line saying why.
"""

from __future__ import annotations

import argparse
import copy
import gc
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import numpy as np  # noqa: E402

RATE_HZ = 90.0
DT = 1.0 / RATE_HZ
IDENTITY = (0.0, 0.0, 0.0, 1.0)

# case 2: the tear strokes
STEP = 0.002  # 2 mm per sample
BLADE_LENGTH = 0.3
TIP_Y = -0.05
STROKE_X = (-0.05, 0.05, 0.15)
STROKE_Z = (-0.15, 0.2)

# cases 3 and 4: the grab
GRAB_POINT = (0.1, 0.104, 0.05)  # the top of the back
PULL = 0.05  # metres
PULL_DIR = np.array([0.0, 1.0, 0.0])
DRAG_PERIOD_S = 2.0
DRAG_SECONDS = 5.0

SESSION_ID = "default"  # lacero-sim's default session id (the frame's envelope carries it)
FRAME_TARGET_B = 8000  # "8 KB" read as 8000 bytes (the stricter reading; 8 KiB would be 8192)

TARGETS = {
    "decompose_3365_d0.1_median_ms": 1.0,
    "ratio_decompose_3365_d0.1_over_kdtree": 0.2,
    "decompose_35k_d0.1_median_ms": 10.0,
    "after_tear_3365_p50_ms": 0.1,
    "after_tear_3365_p99_ms": 0.1,
    "physics_step_3365_d0.1_median_ms": 0.1,
    "physics_step_3365_d0.1_p99_ms": 0.1,
    "physics_step_35k_d0.05_median_ms": 1.0,
    "physics_step_35k_d0.05_p99_ms": 1.0,
    "frame_bytes_avg_while_pulled": FRAME_TARGET_B,
}

DECOMPOSE_CASES = (("bunny_3365", 0.1), ("bunny_3365", 0.05), ("bunny_35k", 0.1), ("bunny_35k", 0.05))
PHYSICS_CASES = (("bunny_3365", 0.1), ("bunny_35k", 0.05))


def ms_since(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def git_state() -> dict:
    """The commit measured and the files changed on top of it (the figures are of the working tree)."""
    import subprocess

    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=common.REPO, capture_output=True, text=True, timeout=10).stdout
        except (OSError, subprocess.SubprocessError):
            return ""

    return {"head": git("rev-parse", "HEAD").strip() or None,
            "modified": [ln[3:] for ln in git("status", "--porcelain", "--untracked-files=no").splitlines()]}


def load_sources(models: Path) -> tuple[dict, list]:
    """The meshes found, each loaded once (copies are made per repetition), and the reasons for any skipped."""
    from lacero_server.mesh.io import load_mesh

    sources, skipped = {}, []
    for name in ("bunny_3365", "bunny_35k"):
        p = models / f"{name}.obj"
        if p.is_file():
            sources[name] = load_mesh(p).mesh
        else:
            why = f"{p} not found" if models.is_dir() else f"{models} not found"
            skipped.append({"mesh": name, "reason": why})
            print(f"skipped: {name}: {why}; its cases are not measured")
    return sources, skipped


def fresh(mesh):
    """An untouched copy of a loaded TissueMesh (capacity, corner attributes and version as loaded)."""
    return copy.deepcopy(mesh)


def positions_and_use(mesh):
    from lacero_server.softbody import particles

    n = mesh.vertex_count
    pos = np.ascontiguousarray(mesh.vertex_pos[:n], np.float64)
    use = particles.referenced_vertices(mesh.face_vert, mesh.face_alive, n) > 0
    return pos, use


# -- case 1: decomposition -------------------------------------------------------------------------------------


def kdtree_clusters(pos: np.ndarray, use: np.ndarray, d: float) -> tuple[np.ndarray, int]:
    """The peer: greedy range-d clustering with a cKDTree ball query per seed. Returns (seed vertex slots,
    total memberships)."""
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(use)
    p = pos[idx]
    tree = cKDTree(p)
    covered = np.zeros(len(p), np.bool_)
    seeds = []
    members = 0
    i = 0
    n = len(p)
    while i < n:
        rest = covered[i:]
        j = int(rest.argmin())  # the first False (short-circuits on bool)
        if rest[j]:
            break
        i += j
        seeds.append(i)
        hit = tree.query_ball_point(p[i], d, return_sorted=False)
        covered[hit] = True
        members += len(hit)
        i += 1
    return idx[np.asarray(seeds, np.int64)], members


def decompose_case(sources: dict, runs: int) -> dict:
    from lacero_server.softbody import particles

    cases = [(m, d) for m, d in DECOMPOSE_CASES if m in sources]
    inputs = {m: positions_and_use(sources[m]) for m in {m for m, _ in cases}}
    ours = {c: [] for c in cases}
    peer = {c: [] for c in cases}
    for _ in range(3):  # warm-up
        for m, d in cases:
            particles.decompose(*inputs[m], d)
            kdtree_clusters(*inputs[m], d)
    gc.collect()
    for _ in range(runs):
        for m, d in cases:
            pos, use = inputs[m]
            t0 = time.perf_counter()
            particles.decompose(pos, use, d)
            ours[(m, d)].append(ms_since(t0))
            t0 = time.perf_counter()
            kdtree_clusters(pos, use, d)
            peer[(m, d)].append(ms_since(t0))
    out = {}
    for m, d in cases:
        pos, use = inputs[m]
        dec = particles.decompose(pos, use, d)
        seeds, members = kdtree_clusters(pos, use, d)
        o, p = float(np.median(ours[(m, d)])), float(np.median(peer[(m, d)]))
        out[f"{m}_d{d:g}"] = {
            "mesh": m, "d": d, "vertices": int(use.sum()), "runs": runs,
            "median_ms": round(o, 4), **{f"ours_{k}": v for k, v in common.summary(ours[(m, d)]).items()},
            "kdtree_median_ms": round(p, 4),
            **{f"kdtree_{k}": v for k, v in common.summary(peer[(m, d)]).items()},
            "ratio_over_kdtree": round(o / p, 4),
            "particles": int(dec.particle_count), "kdtree_particles": int(len(seeds)),
            "same_seeds": bool(len(seeds) == dec.particle_count and np.array_equal(seeds, dec.seeds)),
            "memberships": int(dec.vm_n.sum()), "kdtree_memberships": int(members),
            "max_particles_per_vertex": int(dec.vm_n.max()),
        }
    return out


# -- case 2: the particle map after each tear step -------------------------------------------------------------


def tear_samples():
    """[(key, [BladeSample])]: one stroke per x, blade vertical, 2 mm steps along z."""
    from lacero_server.tear.blade import blade_segment
    from lacero_server.tear.engine import BladeSample

    z0, z1 = STROKE_Z
    n = int(round((z1 - z0) / STEP)) + 1
    strokes = []
    for k, x in enumerate(STROKE_X):
        samples = []
        for i in range(n):
            tip, end = blade_segment((x, TIP_Y, z0 + (z1 - z0) * i / (n - 1)), IDENTITY, BLADE_LENGTH)
            samples.append(BladeSample(tip, end, True))
        strokes.append((f"stroke-{k}", samples))
    return strokes


def tear_rep(src, strokes, probe=None) -> dict:
    """One repetition on a fresh copy: the session's tear path, after_tear and engine.step timed separately."""
    from lacero_server.softbody.body import SoftBody
    from lacero_server.tear.engine import TearEngine

    mesh = fresh(src)
    engine = TearEngine(mesh, width=0.0)
    soft = SoftBody(mesh)
    p0 = soft.particle_count
    gc.collect()
    after, step, steps, empty = [], [], 0, 0
    for key, samples in strokes:
        for s in samples:
            t0 = time.perf_counter()
            r = engine.step(s, key=key)
            t1 = time.perf_counter()
            steps += 1
            if r.record.is_empty:
                empty += 1
                continue
            if probe is not None:
                probe["on"] = True
            t2 = time.perf_counter()
            soft.after_tear(r)
            t3 = time.perf_counter()
            if probe is not None:
                probe["on"] = False
                probe["total"].append((t3 - t2) * 1e3)
            step.append((t1 - t0) * 1e3)
            after.append((t3 - t2) * 1e3)
        engine.end_stroke(key)
    return {"after": after, "step": step, "steps": steps, "empty": empty, "defects": int(engine.defects),
            "particles_before": p0, "particles_after": int(soft.particle_count),
            "vertices_before": int(src.vertex_count), "vertices_after": int(mesh.vertex_count),
            "faces_after": int(mesh.face_count), "pairs_after": int(len(soft.pairs))}


def breakdown(src, strokes) -> dict:
    """One more pass with kernels.tear_update and SoftBody._rebuild_pairs wrapped in timers (for information;
    the wrappers add a little to the total, so the table's after_tear figures come from the unwrapped runs)."""
    from lacero_server.softbody import body as body_mod
    from lacero_server.softbody.body import SoftBody

    probe = {"on": False, "total": [], "kernel": [], "pairs": []}
    kernel = getattr(body_mod.kernels, "tear_update", None)
    rebuild = getattr(SoftBody, "_rebuild_pairs", None)
    if kernel is None or rebuild is None:
        return {"skipped": "SoftBody no longer has kernels.tear_update / _rebuild_pairs to wrap"}

    def timed_kernel(*a):
        t0 = time.perf_counter()
        out = kernel(*a)
        if probe["on"]:
            probe["kernel"].append(ms_since(t0))
        return out

    def timed_rebuild(self, *a, **kw):
        t0 = time.perf_counter()
        out = rebuild(self, *a, **kw)
        if probe["on"]:
            probe["pairs"].append(ms_since(t0))
        return out

    body_mod.kernels.tear_update = timed_kernel
    SoftBody._rebuild_pairs = timed_rebuild
    try:
        tear_rep(src, strokes, probe)
    finally:
        body_mod.kernels.tear_update = kernel
        SoftBody._rebuild_pairs = rebuild
    if not (len(probe["total"]) == len(probe["kernel"]) == len(probe["pairs"])):
        return {"skipped": "after_tear no longer calls tear_update and _rebuild_pairs once per step"}
    rest = [t - k - p for t, k, p in zip(probe["total"], probe["kernel"], probe["pairs"])]
    return {"after_tear_wrapped": common.summary(probe["total"]), "tear_update_kernel": common.summary(probe["kernel"]),
            "rebuild_pairs": common.summary(probe["pairs"]), "rest_python": common.summary(rest)}


def after_tear_case(src, reps: int) -> dict:
    strokes = tear_samples()
    tear_rep(src, strokes)  # untimed: compiles anything warm_up() missed
    runs = [tear_rep(src, strokes) for _ in range(reps)]
    after = [t for r in runs for t in r["after"]]
    step = [t for r in runs for t in r["step"]]
    a, s = common.summary(after), common.summary(step)
    r0 = runs[0]
    return {
        "reps": reps, "strokes": len(strokes), "samples_per_stroke": len(strokes[0][1]),
        "steps_per_rep": r0["steps"], "empty_steps_per_rep": r0["empty"], "torn_steps_per_rep": len(r0["after"]),
        "after_tear": a, "tear_step": s,
        "ratio_p50_after_tear_over_tear_step": round(a["p50_ms"] / s["p50_ms"], 4),
        "ratio_p99_after_tear_over_tear_step": round(a["p99_ms"] / s["p99_ms"], 4),
        "defects_per_rep": [r["defects"] for r in runs],
        "particles": [r0["particles_before"], sorted({r["particles_after"] for r in runs})],
        "vertices": [r0["vertices_before"], sorted({r["vertices_after"] for r in runs})],
        "faces_after": sorted({r["faces_after"] for r in runs}),
        "pairs_after": sorted({r["pairs_after"] for r in runs}),
        "breakdown": breakdown(src, strokes),
    }


# -- case 3: the physics step ------------------------------------------------------------------------------------


def grab_target(soft) -> tuple[int, np.ndarray]:
    """The vertex nearest to GRAB_POINT, and the tool position that grabs it (the vertex itself)."""
    v, _ = soft.nearest_vertex(np.array(GRAB_POINT))
    return v, soft.mesh.vertex_pos[v].copy()


class NumpyBlend:
    """The peer: rest + sum of weighted particle displacements, vectorised, over the columns in use."""

    def __init__(self, soft):
        n = soft.mesh.vertex_count
        k = int(soft.vm_n[:n].max())
        cols = np.arange(k)
        live = (cols[None, :] < soft.vm_n[:n, None]) & (soft.ref[:n, None] > 0)
        self.n = n
        self.part = np.where(live, soft.vm_part[:n, :k], 0).astype(np.intp)
        self.w = np.where(live, soft.vm_w[:n, :k], 0.0)[:, :, None]
        self.rest = soft.rest_v[:n].copy()
        self.drawn = (soft.ref[:n] > 0) & (soft.vm_n[:n] > 0)
        self.out = np.empty((n, 3))

    def __call__(self, p_pos, p_rest):
        disp = p_pos - p_rest
        np.add(self.rest, (self.w * disp[self.part]).sum(axis=1), out=self.out)
        return self.out


def physics_case(src, d: float) -> dict:
    from lacero_server.softbody import kernels
    from lacero_server.softbody.body import PhysicsParams, SoftBody

    mesh = fresh(src)
    soft = SoftBody(mesh, PhysicsParams(d=d))
    v, tool0 = grab_target(soft)
    peer = NumpyBlend(soft)
    spheres = np.zeros((0, 4))
    reach = 0.05 * mesh.extent()  # the session's GRAB_REACH_FRACTION
    if soft.grab("grabber", tool0, reach) < 0:
        raise RuntimeError("grab failed")
    n = mesh.vertex_count
    hi_ = soft.p_high
    blend_out = np.empty_like(mesh.vertex_pos)
    steps = int(round(DRAG_SECONDS * RATE_HZ))
    # untimed: a few steps to compile anything warm_up() missed
    for _ in range(3):
        soft.step(DT, {"grabber": tool0}, spheres)
        peer(soft.p_pos[:hi_], soft.p_rest[:hi_])
    gc.collect()
    t_step, t_peer, t_blend = [], [], []
    blend_ok = True
    err = 0.0
    held = []
    for i in range(steps):
        s = 0.5 * PULL * (1.0 - math.cos(2.0 * math.pi * (i + 1) * DT / DRAG_PERIOD_S))
        tools = {"grabber": tool0 + s * PULL_DIR}
        t0 = time.perf_counter()
        soft.step(DT, tools, spheres)
        t_step.append(ms_since(t0))
        pp, pr = soft.p_pos[: soft.p_high], soft.p_rest[: soft.p_high]
        t0 = time.perf_counter()
        out = peer(pp, pr)
        t_peer.append(ms_since(t0))
        if blend_ok:
            t0 = time.perf_counter()
            try:
                kernels.blend(n, soft.rest_v, soft.vm_part, soft.vm_n, soft.vm_w, soft.p_pos, soft.p_rest,
                              blend_out)
                t_blend.append(ms_since(t0))
            except TypeError:  # the kernel's signature changed: leave this information figure out
                blend_ok = False
                t_blend = []
        err = max(err, float(np.abs(out[peer.drawn] - mesh.vertex_pos[:n][peer.drawn]).max()))
        held.append(float(np.linalg.norm(mesh.vertex_pos[v] - tools["grabber"])))
    st, pe = common.summary(t_step), common.summary(t_peer)
    bl = common.summary(t_blend) if t_blend else None
    med = float(np.median(t_step))
    return {
        "d": d, "vertices": n, "particles": soft.particle_count, "coupling_pairs": int(len(soft.pairs)),
        "grabbed_vertex": v, "particles_held": int(soft.vm_n[v]), "steps": steps,
        "step_median_ms": round(med, 4), "step": st,
        "numpy_blend_median_ms": round(float(np.median(t_peer)), 4), "numpy_blend": pe,
        "kernel_blend_median_ms": round(float(np.median(t_blend)), 4) if t_blend else None, "kernel_blend": bl,
        "ratio_step_over_numpy_blend": round(med / float(np.median(t_peer)), 4),
        "numpy_blend_max_abs_diff_m": err,
        "grabbed_vertex_max_distance_from_tool_m": round(max(held), 9),
        "max_particle_displacement_m": round(soft.max_displacement(), 5),
    }


# -- case 4: frames ------------------------------------------------------------------------------------------------


def frames_case(src) -> dict:
    from lacero_protocol import digest as dg
    from lacero_protocol.messages import Frame
    from lacero_server.service.digest import face_total, vertex_total
    from lacero_server.service.frames import FrameEncoder
    from lacero_server.service.session import GRAB_REACH_FRACTION, SLEEP_SPEED_FRACTION, SLEEP_STEPS
    from lacero_server.softbody.body import PhysicsParams, SoftBody

    mesh = fresh(src)
    n = mesh.vertex_count
    lo, hi = mesh.vertex_pos[:n].min(axis=0), mesh.vertex_pos[:n].max(axis=0)
    size = float((hi - lo).max())
    soft = SoftBody(mesh, PhysicsParams())
    enc = FrameEncoder(lo, hi, mesh.vertex_pos[:n])
    faces = mesh.alive_faces()
    digest = dg.add(vertex_total(np.arange(n), enc.sent32[:n]), face_total(faces, mesh.face_vert[faces]))
    empty_u4, empty_q, empty_f = np.zeros(0, np.uint32), np.zeros((0, 3), np.uint16), np.zeros((0, 3), np.float32)
    state = {"seq": 0, "digest": digest}
    log = []  # one row per step: phase, bytes (0: no frame), float32 peer bytes, vertices, exact vertices

    def send(phase: str, final: bool = False) -> None:
        t0 = time.perf_counter()
        out = enc.encode(mesh.vertex_count, mesh.vertex_pos, soft.ref, final)
        if out is None:
            log.append((phase, 0, 0, 0, 0, ms_since(t0)))
            return
        ids, mask, q, exact_ids, exact_pos, change = out
        state["digest"] = dg.add(state["digest"], change)
        seq = state["seq"]
        frame = Frame(SESSION_ID, seq + 1, seq, mesh.version, soft.time, enc.origin, enc.step, ids, mask, q,
                      exact_ids, exact_pos, state["digest"])
        size_b = len(frame.encode())
        cost = ms_since(t0)
        state["seq"] = seq + 1
        all_ids = np.concatenate([frame.slots(), exact_ids])
        f32 = Frame(SESSION_ID, seq + 1, seq, mesh.version, soft.time, enc.origin, enc.step, empty_u4, b"",
                    empty_q, all_ids, enc.sent32[all_ids] if len(all_ids) else empty_f, state["digest"])
        log.append((phase, size_b, len(f32.encode()), len(all_ids), len(exact_ids), cost))

    spheres = np.zeros((0, 4))
    rest_steps, pull_steps, hold_steps, settle_max, after_steps = 45, 90, 45, 270, 90
    for _ in range(rest_steps):  # at rest, nothing grabbed (a session would not even tick)
        soft.step(DT, {}, spheres)
        send("rest_before")
    v, tool0 = grab_target(soft)
    if soft.grab("grabber", tool0, GRAB_REACH_FRACTION * size) < 0:
        raise RuntimeError("grab failed")
    tool = tool0
    for i in range(pull_steps):
        tool = tool0 + PULL * (i + 1) / pull_steps * PULL_DIR
        soft.step(DT, {"grabber": tool}, spheres)
        send("pull")
    for _ in range(hold_steps):
        soft.step(DT, {"grabber": tool}, spheres)
        send("hold")
    pulled_by = float(np.linalg.norm(mesh.vertex_pos[v] - (tool0)))
    soft.release("grabber")
    slow, slept_after, snapped = 0, None, None
    for i in range(settle_max):  # the session's _tick with no tool: sleep after SLEEP_STEPS slow steps
        vmax = soft.step(DT, {}, spheres)
        send("settle")
        if vmax > SLEEP_SPEED_FRACTION * size:
            slow = 0
            continue
        slow += 1
        if slow >= SLEEP_STEPS:  # as Session._tick with no collider
            snapped = soft.settle(1e-3 * size, SLEEP_SPEED_FRACTION * size)
            send("final", final=True)
            slept_after = i + 1
            break
    for _ in range(after_steps):  # asleep: stepping anyway must send nothing
        soft.step(DT, {}, spheres)
        send("rest_after")

    def phase_stats(phases) -> dict:
        rows = [r for r in log if r[0] in phases]
        sent = [r for r in rows if r[1] > 0]
        b = sum(r[1] for r in sent)
        p = sum(r[2] for r in sent)
        return {"steps": len(rows), "frames": len(sent), "bytes": b, "float32_bytes": p,
                "avg_bytes_per_frame": round(b / len(sent), 1) if sent else 0.0,
                "avg_float32_bytes_per_frame": round(p / len(sent), 1) if sent else 0.0,
                "ratio_over_float32": round(b / p, 4) if p else None,
                "max_bytes": max((r[1] for r in sent), default=0),
                "avg_vertices_per_frame": round(sum(r[3] for r in sent) / len(sent), 1) if sent else 0.0,
                "max_vertices": max((r[3] for r in sent), default=0),
                "exact_vertices": sum(r[4] for r in sent),
                "bytes_per_second": round(b / (len(rows) * DT), 1) if rows else 0.0}

    sent_rows = [r for r in log if r[1] > 0]
    return {
        "vertices": n, "particles": soft.particle_count, "d": soft.params.d, "rate_hz": RATE_HZ,
        "threshold_m": enc.threshold, "grabbed_vertex": v, "pull_m": PULL,
        "grabbed_vertex_moved_m": round(pulled_by, 5),
        "settled_after_steps": slept_after, "settle_max_steps": settle_max, "settle_snapped_to_rest": snapped,
        "pull": phase_stats({"pull"}), "pull_and_hold": phase_stats({"pull", "hold"}),
        "settle_and_final": phase_stats({"settle", "final"}),
        "whole_run": phase_stats({"rest_before", "pull", "hold", "settle", "final", "rest_after"}),
        "frames_sent": len(sent_rows),
        "frames_at_rest": sum(1 for r in log if r[0] in ("rest_before", "rest_after") and r[1] > 0),
        "rest_steps": rest_steps + after_steps,
        "final_frame_bytes": next((r[1] for r in log if r[0] == "final"), 0),
        "encode_and_frame_ms": common.summary([r[5] for r in sent_rows]),
    }


# -- report -------------------------------------------------------------------------------------------------------


def fmt(x, unit="ms", digits=3):
    return "n/a" if x is None else (f"{x:.{digits}f} {unit}".rstrip() if unit else f"{x:.{digits}f}")


def build_table(res: dict) -> tuple[list, dict]:
    rows, checks = [], {}

    def add(figure, value, target, unit="ms", key=None, digits=3, check_label=None):
        if target is None:
            rows.append((figure, fmt(value, unit, digits), "-", "info"))
            return
        v = common.verdict(value, target)
        rows.append((figure, fmt(value, unit, digits), f"<= {target:g} {unit}".rstrip(), v))
        if key:
            checks[key] = {"value": value, "target": target, "result": v}

    dc = res.get("decompose", {})
    for key, c in dc.items():
        m, d = c["mesh"], c["d"]
        tkey = f"decompose_{m.split('_')[1]}_d{d:g}_median_ms"
        add(f"decompose {m} d={d:g} median ({c['particles']} particles)", c["median_ms"], TARGETS.get(tkey),
            key=tkey)
        add("  cKDTree greedy ball-query peer, median", c["kdtree_median_ms"], None)
        rkey = f"ratio_decompose_{m.split('_')[1]}_d{d:g}_over_kdtree"
        add(f"  ratio decompose / cKDTree peer ({m}, d={d:g})", c["ratio_over_kdtree"], TARGETS.get(rkey), unit="",
            key=rkey)
        same = c["kdtree_particles"] == c["particles"]
        rows.append((f"  peer particle count ({m}, d={d:g})", f"{c['kdtree_particles']} vs {c['particles']}"
                     f"{', same seeds' if c['same_seeds'] else ', seeds differ'}", "equal",
                     "PASS" if same else "MISS"))
        checks[f"peer_same_particle_count_{m}_d{d:g}"] = {"value": c["kdtree_particles"], "target": c["particles"],
                                                         "result": "PASS" if same else "MISS"}
    at = res.get("after_tear")
    if at:
        a, s = at["after_tear"], at["tear_step"]
        tag = f"{at['torn_steps_per_rep']} torn steps x {at['reps']}"
        add(f"after_tear p50 (bunny_3365, 2 mm steps, {tag})", a["p50_ms"], TARGETS["after_tear_3365_p50_ms"],
            key="after_tear_3365_p50_ms")
        add("after_tear p99", a["p99_ms"], TARGETS["after_tear_3365_p99_ms"], key="after_tear_3365_p99_ms")
        add("after_tear max", a["max_ms"], None)
        rows.append(("  tear step (engine.step) p50 / p99, same steps", f"{s['p50_ms']:.3f} / {s['p99_ms']:.3f} ms",
                     "-", "info"))
        rows.append(("  ratio after_tear / tear step, p50 / p99",
                     f"{at['ratio_p50_after_tear_over_tear_step']:.3f} / "
                     f"{at['ratio_p99_after_tear_over_tear_step']:.3f}", "-", "info"))
        b = at["breakdown"]
        if "skipped" not in b:
            rows.append(("  after_tear split p50: tear_update / coupling-pair rebuild / rest",
                         f"{b['tear_update_kernel']['p50_ms']:.3f} / {b['rebuild_pairs']['p50_ms']:.3f} / "
                         f"{b['rest_python']['p50_ms']:.3f} ms", "-", "info"))
    ph = res.get("physics", {})
    for key, c in ph.items():
        m = key.split("_d")[0]
        short = m.split("_")[1]
        tk = f"physics_step_{short}_d{c['d']:g}"
        add(f"physics step {m} d={c['d']:g} ({c['particles']} particles) median, grabbed + dragged",
            c["step_median_ms"], TARGETS.get(f"{tk}_median_ms"), key=f"{tk}_median_ms")
        add("  physics step p99", c["step"]["p99_ms"], TARGETS.get(f"{tk}_p99_ms"), key=f"{tk}_p99_ms")
        add("  numpy vertex blend peer, median", c["numpy_blend_median_ms"], None)
        add("  ratio physics step / numpy blend (median)", c["ratio_step_over_numpy_blend"], None, unit="")
        if c["kernel_blend_median_ms"] is not None:
            add("  kernels.blend alone, median", c["kernel_blend_median_ms"], None)
    fr = res.get("frames")
    if fr:
        p, ph_, w = fr["pull"], fr["pull_and_hold"], fr["whole_run"]
        add(f"frame bytes avg while pulled (5 cm / 1 s, {p['frames']} frames)", p["avg_bytes_per_frame"],
            TARGETS["frame_bytes_avg_while_pulled"], unit="B", digits=0, key="frame_bytes_avg_while_pulled")
        rows.append(("  float32 peer, same frames, avg / ratio ours / peer",
                     f"{p['avg_float32_bytes_per_frame']:.0f} B / {p['ratio_over_float32']:.3f}", "-", "info"))
        rows.append(("  vertices per frame while pulled, avg / max",
                     f"{p['avg_vertices_per_frame']:.0f} / {p['max_vertices']} of {fr['vertices']}", "-", "info"))
        add(f"frame bytes avg, pull + hold ({ph_['frames']} frames)", ph_["avg_bytes_per_frame"], None, unit="B",
            digits=0)
        add(f"frame bytes avg, whole run ({w['frames']} frames sent over {w['steps']} steps)",
            w["avg_bytes_per_frame"], None, unit="B", digits=0)
        rows.append(("  float32 peer, whole run, avg / ratio",
                     f"{w['avg_float32_bytes_per_frame']:.0f} B / {w['ratio_over_float32']:.3f}", "-", "info"))
        rows.append(("  settled (session sleep) after release", f"{fr['settled_after_steps']} steps, final frame "
                     f"{fr['final_frame_bytes']} B", "-", "info"))
        ok = fr["frames_at_rest"] == 0
        rows.append((f"frames sent at rest ({fr['rest_steps']} steps before the grab and after sleep)",
                     str(fr["frames_at_rest"]), "0", "PASS" if ok else "MISS"))
        checks["frames_at_rest"] = {"value": fr["frames_at_rest"], "target": 0, "result": "PASS" if ok else "MISS"}
        e = fr["encode_and_frame_ms"]
        rows.append(("  encode + Frame.encode per frame sent, p50 / p99", f"{e['p50_ms']:.3f} / {e['p99_ms']:.3f} ms",
                     "-", "info"))
    return rows, checks


def notes(res: dict) -> list[str]:
    out = []
    if res.get("compiles_during_timing"):
        out.append(f"WARNING: {res['compiles_during_timing']} numba signature(s) were compiled during the timed "
                   "runs; some timings include JIT compilation")
    for s in res.get("skipped", []):
        out.append(f"skipped {s['mesh']}: {s['reason']}")
    timed = []
    if res.get("after_tear"):
        timed += [("after_tear", res["after_tear"]["after_tear"]), ("tear step", res["after_tear"]["tear_step"])]
    timed += [(f"physics step {k}", c["step"]) for k, c in res.get("physics", {}).items()]
    for label, t in timed:
        if t["p99_ms"] > 5.0 * max(t["p50_ms"], 1e-6):
            out.append(f"{label}: p99 {t['p99_ms']} ms is {t['p99_ms'] / t['p50_ms']:.1f}x its p50 (max "
                       f"{t['max_ms']} ms); when every case shows this at once the machine stalled during the run")
    for key, c in res.get("decompose", {}).items():
        if not c["same_seeds"]:
            out.append(f"decompose {key}: the cKDTree peer's seeds differ from decompose's "
                       f"({c['kdtree_particles']} vs {c['particles']} particles)")
    at = res.get("after_tear")
    if at:
        if max(at["defects_per_rep"]) > 0:
            out.append(f"after_tear: tear defects per repetition {at['defects_per_rep']}")
        out.append(f"after_tear: {at['strokes']} strokes of {at['samples_per_stroke']} samples; "
                   f"{at['empty_steps_per_rep']} of {at['steps_per_rep']} steps per repetition changed nothing "
                   "(stroke starts, and where the blade is clear of the surface) and are not timed; particles "
                   f"{at['particles'][0]} -> {at['particles'][1]}, vertices {at['vertices'][0]} -> "
                   f"{at['vertices'][1]}")
        b = at["breakdown"]
        if "skipped" in b:
            out.append(f"after_tear split not measured: {b['skipped']}")
        else:
            out.append(f"after_tear split (one wrapped pass, p50 / p99 ms): tear_update kernel "
                       f"{b['tear_update_kernel']['p50_ms']} / {b['tear_update_kernel']['p99_ms']}, coupling-pair "
                       f"rebuild {b['rebuild_pairs']['p50_ms']} / {b['rebuild_pairs']['p99_ms']}, rest (Python "
                       f"glue in after_tear) {b['rest_python']['p50_ms']} / {b['rest_python']['p99_ms']}")
    for key, c in res.get("physics", {}).items():
        if c["numpy_blend_max_abs_diff_m"] > 1e-12:
            out.append(f"physics {key}: the numpy blend differs from the step's positions by up to "
                       f"{c['numpy_blend_max_abs_diff_m']:.3g} m")
        out.append(f"physics {key}: {c['particles_held']} particle(s) held by the grab; the grabbed vertex stays "
                   f"within {c['grabbed_vertex_max_distance_from_tool_m']:.3g} m of the tool; peer output matches "
                   f"the step's to {c['numpy_blend_max_abs_diff_m']:.3g} m")
    fr = res.get("frames")
    if fr:
        out.append(f"frames: '8 KB' read as {FRAME_TARGET_B} B; the grabbed vertex moved "
                   f"{fr['grabbed_vertex_moved_m']} m by the end of the hold; bytes are whole encoded Frame "
                   f"messages (msgpack envelope included, session id '{SESSION_ID}'), the peer uses the same "
                   "envelope with every vertex as float32")
        out.append(f"frames: the final frame after settle() is {fr['final_frame_bytes']} B (every vertex whose "
                   "float32 value still differs, sent as float32)")
        if fr["settled_after_steps"] is None:
            out.append(f"frames: the body did not come to rest within {fr['settle_max_steps']} steps after release")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=31, help="timed decomposition runs per case (default 31, >= 25)")
    ap.add_argument("--reps", type=int, default=5, help="repetitions of the tear strokes (default 5)")
    # bench/run_all.py passes its extra arguments to every script: ignore (and say so) the ones meant for others
    args, unknown = ap.parse_known_args(argv)
    if unknown:
        print(f"ignored arguments (not this script's): {' '.join(unknown)}")
    t_start = time.perf_counter()

    mach = common.machine()
    common.print_machine(mach)
    common.flush()
    res: dict = {"bench": "softbody", "machine": mach, "percentiles": "nearest-rank", "git": git_state()}

    from lacero_server.tear.warmup import warm_up

    res["in_process_warm_up_ms"] = round(warm_up(), 1)
    sources, skipped = load_sources(common.MODELS)
    res["skipped"] = skipped
    sig0 = common.dispatcher_signatures()
    # untimed passes of everything, so that any signature warm_up() does not cover is compiled now
    if sources:
        from lacero_server.softbody import particles

        for m in sources:
            particles.decompose(*positions_and_use(sources[m]), 0.1)
        b = sources.get("bunny_3365")
        if b is not None:
            tear_rep(b, tear_samples())
            frames_case(b)
        for m, d in PHYSICS_CASES:
            if m in sources:
                physics_case(sources[m], d)
    res["signatures_compiled_after_warm_up"] = common.dispatcher_signatures() - sig0
    sig1 = common.dispatcher_signatures()

    if sources:
        print("decomposition ...", flush=True)
        res["decompose"] = decompose_case(sources, max(25, args.runs))
    if "bunny_3365" in sources:
        print("after_tear ...", flush=True)
        res["after_tear"] = after_tear_case(sources["bunny_3365"], max(1, args.reps))
    res["physics"] = {}
    for m, d in PHYSICS_CASES:
        if m in sources:
            print(f"physics {m} d={d:g} ...", flush=True)
            res["physics"][f"{m}_d{d:g}"] = physics_case(sources[m], d)
    if "bunny_3365" in sources:
        print("frames ...", flush=True)
        res["frames"] = frames_case(sources["bunny_3365"])
    res["compiles_during_timing"] = common.dispatcher_signatures() - sig1

    rows, checks = build_table(res)
    res["targets"] = TARGETS
    res["checks"] = checks
    res["notes"] = notes(res)
    res["all_targets_met"] = all(c["result"] == "PASS" for c in checks.values()) if checks else None
    res["bench_seconds"] = round(time.perf_counter() - t_start, 1)
    return common.finish("softbody", res, rows)


if __name__ == "__main__":
    sys.exit(main())
