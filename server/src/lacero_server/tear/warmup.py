"""Compile (or load from numba's on-disk cache) every tear kernel before the first real tear."""

from __future__ import annotations

import time

import numpy as np

from ..mesh.default_tissue import slab
from ..mesh.tissue import TissueMesh
from .engine import BladeSample, TearEngine


def warm_up() -> float:
    """Tear a tiny slab once with width 0 and once with a width; return the time it took in milliseconds."""
    t0 = time.perf_counter()
    pos, faces = slab(size=(0.04, 0.03, 0.01), cells=(4, 3, 1))
    for width in (0.0, 0.002):
        mesh = TissueMesh(pos, faces, {"uv": np.zeros((len(faces), 3, 2))})
        engine = TearEngine(mesh, width=width, record_lips=True)
        for x in (-0.01, 0.0, 0.01):
            tip = np.array([x, 0.001 * x, -0.003])
            engine.step(BladeSample(tip, tip + np.array([0.0, 0.0, 0.01]), True))
        engine.open(0.0005)
    from ..service.digest import face_total, vertex_total
    vertex_total(np.arange(len(pos)), pos.astype(np.float32))
    face_total(np.arange(len(faces)), faces.astype(np.uint32))
    return (time.perf_counter() - t0) * 1e3
