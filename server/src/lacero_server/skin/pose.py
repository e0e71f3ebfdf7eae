"""Posing a skinned model: clip sampling, the node hierarchy, joint matrices and linear blend skinning.

One frame is: sample every channel of the clip at time t into the nodes' translation, rotation and scale
(rest values for nodes no channel moves), compose each node's local matrix T R S and its world matrix
(parents come first in the model's node order), take each joint's matrix world @ inverse_bind, and skin
every vertex: ``sum_k w_k M_{j_k} @ v``. The numba kernels here do all of that; ``reference.py`` beside
them has the slow, obvious twins the tests compare them with.

Interpolation follows glTF 2.0: LINEAR (rotations by shortest-path slerp), STEP, and CUBICSPLINE (Hermite,
with tangents scaled by the key interval; rotations renormalised). Before the first key and after the last,
a channel holds its end value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .gltf import Clip, SkinnedModel

_PATH = {"translation": 0, "rotation": 1, "scale": 2}
_INTERP = {"LINEAR": 0, "STEP": 1, "CUBICSPLINE": 2}


@dataclass
class PackedClip:
    """A clip as flat arrays for the sampling kernel."""

    name: str
    duration: float
    node: np.ndarray  # (C,) node per channel
    path: np.ndarray  # (C,) 0 translation, 1 rotation, 2 scale
    interp: np.ndarray  # (C,) 0 LINEAR, 1 STEP, 2 CUBICSPLINE
    start: np.ndarray  # (C + 1,) key offsets
    times: np.ndarray  # (K,)
    values: np.ndarray  # (K, 3, 4): in-tangent, value, out-tangent (only the value for LINEAR and STEP)


def pack_clip(clip: Clip) -> PackedClip:
    c = len(clip.channels)
    start = np.zeros(c + 1, np.int64)
    for i, ch in enumerate(clip.channels):
        start[i + 1] = start[i] + len(ch.times)
    times = np.zeros(start[-1])
    values = np.zeros((start[-1], 3, 4))
    for i, ch in enumerate(clip.channels):
        a, b = start[i], start[i + 1]
        times[a:b] = ch.times
        w = ch.values.shape[-1]
        if ch.interpolation == "CUBICSPLINE":
            values[a:b, :, :w] = ch.values
        else:
            values[a:b, 1, :w] = ch.values
    return PackedClip(clip.name, clip.duration,
                      np.array([ch.node for ch in clip.channels], np.int64),
                      np.array([_PATH[ch.path] for ch in clip.channels], np.int64),
                      np.array([_INTERP[ch.interpolation] for ch in clip.channels], np.int64),
                      start, times, values)


class Skeleton:
    """What posing needs of a :class:`SkinnedModel`, packed once."""

    def __init__(self, model: SkinnedModel):
        n = len(model.node_parent)
        self.parent = model.node_parent
        self.rest_trs = model.node_trs
        self.has_matrix = np.zeros(n, np.bool_)
        self.matrix = np.repeat(np.eye(4)[None], n, axis=0)
        for k, m in model.node_matrix.items():
            self.has_matrix[k] = True
            self.matrix[k] = m
        self.joint_nodes = model.joint_nodes
        self.inverse_bind = np.ascontiguousarray(model.inverse_bind)
        self.clips = [pack_clip(c) for c in model.clips]
        self._trs = np.empty_like(self.rest_trs)
        self._world = np.empty((n, 4, 4))
        self.joint_matrices = np.empty((len(self.joint_nodes), 4, 4))

    def pose(self, clip: int | None, t: float) -> np.ndarray:
        """Joint matrices (J, 4, 4) at time ``t`` of clip ``clip`` (None: the rest pose). Reused buffer."""
        if clip is None:
            empty = _EMPTY_CLIP
            pose_kernel(0.0, self.rest_trs, empty.node, empty.path, empty.interp, empty.start, empty.times,
                        empty.values, self.parent, self.has_matrix, self.matrix, self.joint_nodes,
                        self.inverse_bind, self._trs, self._world, self.joint_matrices)
        else:
            c = self.clips[clip]
            pose_kernel(float(t), self.rest_trs, c.node, c.path, c.interp, c.start, c.times, c.values,
                        self.parent, self.has_matrix, self.matrix, self.joint_nodes, self.inverse_bind, self._trs,
                        self._world, self.joint_matrices)
        return self.joint_matrices

    def world(self, node: int) -> np.ndarray:
        """World matrix of ``node`` in the last pose computed."""
        return self._world[node]


_EMPTY_CLIP = PackedClip("", 0.0, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
                         np.zeros(1, np.int64), np.zeros(0), np.zeros((0, 3, 4)))


@njit(cache=True, nogil=True)
def _key(times, a, b, t):
    """Index k of the interval [times[k], times[k+1]] holding t (a <= k < b - 1) and the fraction within it;
    (a, 0) before the first key, (b - 1, 0) at or after the last."""
    if t <= times[a]:
        return a, 0.0
    if t >= times[b - 1]:
        return b - 1, 0.0
    lo, hi = a, b - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if times[mid] <= t:
            lo = mid
        else:
            hi = mid
    dt = times[lo + 1] - times[lo]
    return lo, (t - times[lo]) / dt if dt > 0 else 0.0


@njit(cache=True, nogil=True)
def _sample(t, kind, path, times, values, a, b, out):
    """One channel at time t into out (3 or 4 values)."""
    k, u = _key(times, a, b, t)
    width = 4 if path == 1 else 3
    if k == b - 1 or kind == 1 or u == 0.0:
        for i in range(width):
            out[i] = values[k, 1, i]
        return
    if kind == 0:
        if path == 1:  # shortest-path slerp
            d = 0.0
            for i in range(4):
                d += values[k, 1, i] * values[k + 1, 1, i]
            sign = 1.0
            if d < 0.0:
                sign = -1.0
                d = -d
            if d > 0.9995:
                w0, w1 = 1.0 - u, u
            else:
                th = np.arccos(d)
                s = np.sin(th)
                w0, w1 = np.sin((1.0 - u) * th) / s, np.sin(u * th) / s
            n = 0.0
            for i in range(4):
                out[i] = w0 * values[k, 1, i] + sign * w1 * values[k + 1, 1, i]
                n += out[i] * out[i]
            n = np.sqrt(n)
            for i in range(4):
                out[i] /= n
        else:
            for i in range(3):
                out[i] = (1.0 - u) * values[k, 1, i] + u * values[k + 1, 1, i]
        return
    # CUBICSPLINE: Hermite between the keys' values with the out-tangent of k and the in-tangent of k + 1
    dt = times[k + 1] - times[k]
    u2 = u * u
    u3 = u2 * u
    h00 = 2 * u3 - 3 * u2 + 1
    h10 = u3 - 2 * u2 + u
    h01 = -2 * u3 + 3 * u2
    h11 = u3 - u2
    n = 0.0
    for i in range(width):
        out[i] = (h00 * values[k, 1, i] + h10 * dt * values[k, 2, i] + h01 * values[k + 1, 1, i]
                  + h11 * dt * values[k + 1, 0, i])
        n += out[i] * out[i]
    if path == 1:
        n = np.sqrt(n)
        for i in range(4):
            out[i] /= n


@njit(cache=True, nogil=True)
def _compose(trs, out):
    """The 4x4 matrix T R S of translation, rotation (x, y, z, w) and scale."""
    x, y, z, w = trs[3], trs[4], trs[5], trs[6]
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if n > 0:
        x, y, z, w = x / n, y / n, z / n, w / n
    sx, sy, sz = trs[7], trs[8], trs[9]
    out[0, 0] = (1 - 2 * (y * y + z * z)) * sx
    out[0, 1] = 2 * (x * y - z * w) * sy
    out[0, 2] = 2 * (x * z + y * w) * sz
    out[1, 0] = 2 * (x * y + z * w) * sx
    out[1, 1] = (1 - 2 * (x * x + z * z)) * sy
    out[1, 2] = 2 * (y * z - x * w) * sz
    out[2, 0] = 2 * (x * z - y * w) * sx
    out[2, 1] = 2 * (y * z + x * w) * sy
    out[2, 2] = (1 - 2 * (x * x + y * y)) * sz
    out[0, 3], out[1, 3], out[2, 3] = trs[0], trs[1], trs[2]
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0


@njit(cache=True, nogil=True)
def pose_kernel(t, rest_trs, ch_node, ch_path, ch_interp, ch_start, times, values, parent, has_matrix, matrix,
                joint_nodes, inverse_bind, trs, world, out):
    """Joint matrices ``out`` (J, 4, 4) of the clip's pose at time t (see the module docstring)."""
    n = rest_trs.shape[0]
    for i in range(n):
        for c in range(10):
            trs[i, c] = rest_trs[i, c]
    buf = np.empty(4)
    for c in range(ch_node.shape[0]):
        _sample(t, ch_interp[c], ch_path[c], times, values, ch_start[c], ch_start[c + 1], buf)
        node = ch_node[c]
        off = 0 if ch_path[c] == 0 else (3 if ch_path[c] == 1 else 7)
        for i in range(4 if ch_path[c] == 1 else 3):
            trs[node, off + i] = buf[i]
    local = np.empty((4, 4))
    for i in range(n):  # parents come first
        if has_matrix[i]:
            for r in range(4):
                for c in range(4):
                    local[r, c] = matrix[i, r, c]
        else:
            _compose(trs[i], local)
        p = parent[i]
        if p < 0:
            for r in range(4):
                for c in range(4):
                    world[i, r, c] = local[r, c]
        else:
            for r in range(4):
                for c in range(4):
                    acc = 0.0
                    for k in range(4):
                        acc += world[p, r, k] * local[k, c]
                    world[i, r, c] = acc
    for j in range(joint_nodes.shape[0]):
        w = joint_nodes[j]
        for r in range(4):
            for c in range(4):
                acc = 0.0
                for k in range(4):
                    acc += world[w, r, k] * inverse_bind[j, k, c]
                out[j, r, c] = acc


@njit(cache=True, nogil=True, fastmath=True)
def skin_kernel(rest, joints, weights, mats, out):
    """Linear blend skinning: out[v] = sum_k weights[v, k] * (mats[joints[v, k]] @ (rest[v], 1))."""
    for v in range(rest.shape[0]):
        x, y, z = rest[v, 0], rest[v, 1], rest[v, 2]
        o0 = o1 = o2 = 0.0
        for k in range(joints.shape[1]):
            w = weights[v, k]
            if w == 0.0:
                continue
            m = joints[v, k]
            o0 += w * (mats[m, 0, 0] * x + mats[m, 0, 1] * y + mats[m, 0, 2] * z + mats[m, 0, 3])
            o1 += w * (mats[m, 1, 0] * x + mats[m, 1, 1] * y + mats[m, 1, 2] * z + mats[m, 1, 3])
            o2 += w * (mats[m, 2, 0] * x + mats[m, 2, 1] * y + mats[m, 2, 2] * z + mats[m, 2, 3])
        out[v, 0] = o0
        out[v, 1] = o1
        out[v, 2] = o2


@njit(cache=True, nogil=True)
def max_distance(a, b, n):
    """Largest distance between rows [0, n) of a and b."""
    m2 = 0.0
    for v in range(n):
        dx = a[v, 0] - b[v, 0]
        dy = a[v, 1] - b[v, 1]
        dz = a[v, 2] - b[v, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 > m2:
            m2 = d2
    return np.sqrt(m2)
