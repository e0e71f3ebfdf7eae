"""Compile (or load from numba's on-disk cache) every kernel a session runs, before the first real request."""

from __future__ import annotations

import gc
import time

import numpy as np

from ..mesh.default_tissue import slab
from ..mesh.tissue import TissueMesh
from .engine import BladeSample, TearEngine


def warm_up() -> float:
    """Tear a tiny slab with width 0 and with a width, under a soft body that is grabbed, probed and framed,
    the way a session does; return the time it took in milliseconds."""
    from ..service.digest import change_total, face_total, vertex_total
    from ..service.frames import FrameEncoder
    from ..softbody.body import SoftBody

    t0 = time.perf_counter()
    pos, faces = slab(size=(0.04, 0.03, 0.01), cells=(4, 3, 1))
    for width in (0.0, 0.002):
        mesh = TissueMesh(pos, faces, {"uv": np.zeros((len(faces), 3, 2))})
        engine = TearEngine(mesh, width=width, record_lips=True)
        soft = SoftBody(mesh)
        frames = FrameEncoder(pos.min(axis=0), pos.max(axis=0), pos)
        for x in (-0.01, 0.0, 0.01):
            tip = np.array([x, 0.001 * x, -0.003])
            r = engine.step(BladeSample(tip, tip + np.array([0.0, 0.0, 0.01]), True))
            if not r.record.is_empty:
                soft.after_tear(r)
                rec = r.record
                pos32 = rec.vertex_pos.astype(np.float32)
                frames.wrote(rec.vertex_ids, pos32)
                change_total(rec.vertex_ids, pos32, rec.face_ids, rec.face_vert, rec.face_removed,
                             r.removed_corners)
        engine.open(0.0005)
        soft.grab("warm-up", pos[0], 0.01)
        soft.step(1 / 90, {"warm-up": pos[0] + 0.001}, np.array([[0.0, 0.0, 0.0, 0.005]]))
        frames.encode(mesh.vertex_count, mesh.vertex_pos, soft.ref)
        soft.release("warm-up")
        soft.settle(1.0)
        frames.encode(mesh.vertex_count, mesh.vertex_pos, soft.ref, final=True)
        engine.rebuild_grid()
    vertex_total(np.arange(len(pos)), pos.astype(np.float32))
    face_total(np.arange(len(faces)), faces.astype(np.uint32))
    _warm_skinning(pos, faces)
    return (time.perf_counter() - t0) * 1e3


def _warm_skinning(pos, faces) -> None:
    """Pose and skin the tiny slab as a two-joint skinned model with one clip of every interpolation."""
    from ..skin.animated import SkinnedTissue
    from ..skin.gltf import Channel, Clip, SkinnedModel
    from ..softbody.body import SoftBody

    n = len(pos)
    joints = np.zeros((n, 4), np.int32)
    joints[:, 1] = 1
    weights = np.zeros((n, 4))
    weights[:, 0], weights[:, 1] = 0.75, 0.25
    trs = np.array([[0, 0, 0, 0, 0, 0, 1, 1, 1, 1], [0.01, 0, 0, 0, 0, 0, 1, 1, 1, 1]], float)
    times = np.array([0.0, 1.0])
    clip = Clip("warm-up", [Channel(1, "translation", "LINEAR", times, np.zeros((2, 3))),
                            Channel(1, "rotation", "LINEAR", times, np.array([[0, 0, 0, 1.0], [0, 0, 0.1, 1.0]])),
                            Channel(0, "scale", "STEP", times, np.ones((2, 3))),
                            Channel(0, "translation", "CUBICSPLINE", times, np.zeros((2, 3, 3)))])
    model = SkinnedModel(None, pos, faces, joints, weights, np.array([0, 1]), np.repeat(np.eye(4)[None], 2, 0),
                         ["root", "child"], np.array([-1, 0]), trs, {}, [clip], mesh_node=0,
                         face_part=np.zeros(len(faces), np.int64))
    corner = {"joints": joints[faces].astype(np.int64), "weights": weights[faces]}
    mesh = TissueMesh(pos, faces, corner)
    skinned = SkinnedTissue(model, mesh, np.eye(4))
    soft = SoftBody(mesh)
    soft.follow_rest(skinned.pose_at(0.5))
    engine = TearEngine(mesh)
    for x in (-0.01, 0.0):  # a tear interpolates the skin influences of the new corners
        tip = np.array([x, 0.001, -0.003])
        r = engine.step(BladeSample(tip, tip + np.array([0.0, 0.0, 0.01]), True))
        if not r.record.is_empty:
            skinned.after_tear(r.record, r.root_corners)


def freeze_loaded() -> None:
    """Collect once, then move every object alive into the collector's permanent generation.

    What a process has loaded by the time it serves (numba's dispatchers, zenoh, the tissue) lives as long as
    the process. A full collection walks all of it, about 20-30 ms on the bench machine, and one can fall in
    the middle of a tear; it also evicts the kernels' code and data from the CPU caches. Call this once, after
    :func:`warm_up` and after loading, right before the first real request."""
    gc.collect()
    gc.freeze()
