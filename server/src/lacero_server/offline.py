"""Offline tearing: a recorded gesture torn into a mesh file, with a timing report.

This is the engine's whole path without a network: validate each sample, turn its pose into a blade
segment, tear, apply the change record, interpolate attributes. ``step_ms`` times exactly that, once per step
(a pair of consecutive active samples); file I/O and the JIT compile are outside it and the compile (or its
load from the on-disk cache) is reported separately as ``cold_start_ms``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from lacero_protocol.gesture import Gesture, GestureSample

from .mesh.tissue import TissueMesh
from .tear.blade import blade_segment
from .tear.engine import BladeSample, TearEngine


def nearest_rank(values, pct: float) -> float:
    """Nearest-rank percentile (the smallest value with at least pct % of the values at or below it)."""
    if not len(values):
        return 0.0
    s = sorted(values)
    k = max(1, math.ceil(pct / 100.0 * len(s)))
    return float(s[k - 1])


def sample_to_blade(sample: GestureSample, blade_length: float) -> BladeSample:
    tip, end = blade_segment(sample.p, sample.q, blade_length)
    return BladeSample(tip, end, sample.active)


def check_tearable(gesture: Gesture) -> None:
    """ValueError unless the gesture can be torn offline: scalpel samples with a blade length (a gesture without
    samples tears nothing, and is fine)."""
    tools = {s.tool for s in gesture.samples}
    if tools and "scalpel" not in tools:
        raise ValueError(f"offline tearing needs scalpel samples; this gesture has none (its samples are a "
                         f"{', '.join(sorted(tools))}'s)")
    if "scalpel" in tools and gesture.tool.blade_length is None:
        raise ValueError("offline tearing needs the scalpel's blade length")


def tear_gesture(mesh: TissueMesh, gesture: Gesture, width: float, opening: float = 0.0,
                 cold_start_ms: float = 0.0) -> tuple[TearEngine, dict]:
    """Tear ``mesh`` in place along the scalpel samples of ``gesture``; return the engine and the report."""
    check_tearable(gesture)
    vertices_in, faces_in = mesh.vertex_count, mesh.face_count
    engine = TearEngine(mesh, width=width, record_lips=opening > 0)
    blade_length = gesture.tool.blade_length
    step_ms = []
    prev_active = False
    for s in gesture.samples:
        if s.tool != "scalpel":
            engine.end_stroke()
            prev_active = False
            continue
        t0 = time.perf_counter()
        engine.step(sample_to_blade(s, blade_length))
        dt = (time.perf_counter() - t0) * 1e3
        if s.active and prev_active:
            step_ms.append(dt)
        prev_active = s.active
    if opening:
        engine.open(opening)
    used = np.unique(mesh.face_vert[mesh.alive_faces()])
    report = {
        "steps": len(step_ms),
        "step_ms": [round(x, 4) for x in step_ms],
        "p50_ms": round(nearest_rank(step_ms, 50), 4),
        "p99_ms": round(nearest_rank(step_ms, 99), 4),
        "max_ms": round(max(step_ms), 4) if step_ms else 0.0,
        "cold_start_ms": round(cold_start_ms, 1),
        "vertices_in": int(vertices_in),
        "faces_in": int(faces_in),
        "vertices_out": int(len(used)),
        "faces_out": int(mesh.face_count),
        "width": float(width),
        "open": float(opening),
        "defects": int(engine.defects),
        "steps_planned_again": int(engine.replanned),
        "steps_adding_slivers": int(engine.slivers_left),
    }
    return engine, report
