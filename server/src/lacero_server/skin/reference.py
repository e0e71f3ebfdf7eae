"""Slow, obvious twins of the posing kernels, for the tests: one channel at a time, matrices built from axis
and angle, the hierarchy walked recursively, skinning as one einsum."""

from __future__ import annotations

import math

import numpy as np

from .gltf import Channel, SkinnedModel


def slerp(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.dot(a, b) < 0:
        b = -b
    d = min(1.0, float(np.dot(a, b)))
    if d > 0.9995:
        q = (1 - u) * a + u * b
    else:
        th = math.acos(d)
        q = (math.sin((1 - u) * th) * a + math.sin(u * th) * b) / math.sin(th)
    return q / np.linalg.norm(q)


def sample_channel(ch: Channel, t: float) -> np.ndarray:
    """The channel's value at time t, by the glTF 2.0 rules, written out."""
    times = ch.times
    cubic = ch.interpolation == "CUBICSPLINE"
    value = (lambda k: ch.values[k, 1]) if cubic else (lambda k: ch.values[k])
    if t <= times[0]:
        return value(0).copy()
    if t >= times[-1]:
        return value(len(times) - 1).copy()
    k = max(i for i in range(len(times) - 1) if times[i] <= t)
    dt = times[k + 1] - times[k]
    u = (t - times[k]) / dt
    if ch.interpolation == "STEP" or u == 0.0:
        return value(k).copy()
    if ch.interpolation == "LINEAR":
        if ch.path == "rotation":
            return slerp(value(k), value(k + 1), u)
        return (1 - u) * value(k) + u * value(k + 1)
    p0, m0 = ch.values[k, 1], ch.values[k, 2] * dt
    p1, m1 = ch.values[k + 1, 1], ch.values[k + 1, 0] * dt
    out = ((2 * u ** 3 - 3 * u ** 2 + 1) * p0 + (u ** 3 - 2 * u ** 2 + u) * m0 + (-2 * u ** 3 + 3 * u ** 2) * p1
           + (u ** 3 - u ** 2) * m1)
    return out / np.linalg.norm(out) if ch.path == "rotation" else out


def rotation_matrix(q) -> np.ndarray:
    """3x3 rotation of the unit quaternion (x, y, z, w), from its axis and angle (Rodrigues)."""
    q = np.asarray(q, float) / np.linalg.norm(q)
    angle = 2 * math.atan2(np.linalg.norm(q[:3]), q[3])
    if np.linalg.norm(q[:3]) < 1e-15:
        return np.eye(3)
    k = q[:3] / np.linalg.norm(q[:3])
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def local_matrix(trs) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation_matrix(trs[3:7]) @ np.diag(trs[7:10])
    m[:3, 3] = trs[:3]
    return m


def joint_matrices_reference(model: SkinnedModel, clip: int | None, t: float) -> np.ndarray:
    trs = model.node_trs.copy()
    if clip is not None:
        for ch in model.clips[clip].channels:
            v = sample_channel(ch, t)
            if ch.path == "translation":
                trs[ch.node, 0:3] = v
            elif ch.path == "rotation":
                trs[ch.node, 3:7] = v
            else:
                trs[ch.node, 7:10] = v

    def world(i: int) -> np.ndarray:
        local = model.node_matrix[i] if i in model.node_matrix else local_matrix(trs[i])
        p = model.node_parent[i]
        return local if p < 0 else world(p) @ local

    return np.array([world(j) @ ib for j, ib in zip(model.joint_nodes, model.inverse_bind)])


def skin_reference(rest: np.ndarray, joints: np.ndarray, weights: np.ndarray, mats: np.ndarray) -> np.ndarray:
    h = np.concatenate([rest, np.ones((len(rest), 1))], axis=1)
    per = np.einsum("vkij,vj->vki", mats[joints], h)[..., :3]
    return np.einsum("vk,vki->vi", weights, per)
