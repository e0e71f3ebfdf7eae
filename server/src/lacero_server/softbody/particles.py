"""Particle decomposition: the seed paper's greedy range-d clustering, on the welded mesh.

A particle holds every vertex within Euclidean range ``d`` of its seed and sits at their centroid; a vertex
may belong to several particles. Seeds are chosen greedily in vertex order: the first vertex not yet in any
particle seeds the next one. Only vertices that a live face references take part.

Membership is stored vertex-major, because that is how it is used (each vertex blends its particles'
motion) and how it changes (a tear adds vertices and moves memberships between particles):

- ``vm_part`` int32 (vertex_capacity, K): the particles of vertex v in columns ``[0, vm_n[v])``;
- ``vm_raw`` float64 (vertex_capacity, K): their blend weights as fixed at decomposition, and
  ``vm_w`` the same renormalised to sum to 1 (renormalised again whenever v's membership changes).

The weight of vertex v in particle p is ``(1 - (r / 2d)^2)^2`` with r the distance from v to p's rest
centroid: smooth, positive (a member is within 2d of the centroid), largest near the centre. The
decomposition computes these raw weights; ``Decomposition.vm_w`` renormalises them on first use.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: initial columns of the vertex-major membership table (grown when a vertex needs more)
INITIAL_COLUMNS = 8


@njit(cache=True, nogil=True)
def _cell_hash(i, j, k, mask):
    return ((i * 73856093) ^ (j * 19349663) ^ (k * 83492791)) & mask


@njit(cache=True, nogil=True)
def membership_weight(r, d):
    """Blend weight of a member at distance r from its particle's centroid (see the module docstring)."""
    x = r / (2.0 * d)
    t = 1.0 - x * x
    if t < 1e-6:
        t = 1e-6
    return t * t


@njit(cache=True, nogil=True)
def decompose_kernel(pos, use, d, vm_part, vm_n, vm_raw, seeds, centroid, count):
    """Greedy range-d clustering of the vertices ``pos[use]``.

    Writes memberships into ``vm_part``/``vm_n`` (columns in particle order) with their blend weights in
    ``vm_raw``, seeds, centroids and member counts. Returns the particle count, -1 if ``vm_part`` has too few
    columns, -2 if ``seeds`` is too short.
    """
    n = pos.shape[0]
    ncol = vm_part.shape[1]
    # hashed grid: counting sort of the vertices by bucket
    nb = 1
    while nb < n:
        nb *= 2
    mask = nb - 1
    inv = 1.0 / d  # cells of d: a ball of radius d meets a 3 x 3 x 3 block of them
    vb = np.empty(n, np.int32)  # each vertex's bucket
    start = np.zeros(nb + 1, np.int32)
    for v in range(n):
        vm_n[v] = 0
        if not use[v]:
            continue
        vb[v] = _cell_hash(np.int64(np.floor(pos[v, 0] * inv)), np.int64(np.floor(pos[v, 1] * inv)),
                           np.int64(np.floor(pos[v, 2] * inv)), mask)
        start[vb[v] + 1] += 1
    for b in range(nb):
        start[b + 1] += start[b]
    fill = start[:nb].copy()
    order = np.empty(start[nb], np.int32)
    spos = np.empty((start[nb], 3))  # positions in bucket order, so a bucket's vertices are read in one sweep
    for v in range(n):
        if use[v]:
            b = vb[v]
            order[fill[b]] = v
            for a in range(3):
                spos[fill[b], a] = pos[v, a]
            fill[b] += 1
    bstamp = np.full(nb, -1, np.int32)
    d2 = d * d
    h = d
    p = 0
    for s in range(n):
        if not use[s] or vm_n[s] > 0:
            continue
        if p >= seeds.shape[0]:
            return -2
        seeds[p] = s
        sx, sy, sz = pos[s, 0], pos[s, 1], pos[s, 2]
        c0 = np.int64(np.floor(sx * inv))
        c1 = np.int64(np.floor(sy * inv))
        c2 = np.int64(np.floor(sz * inv))
        cx = cy = cz = 0.0
        m = 0
        for di in range(-1, 2):
            # distance from the seed to the nearest point of this column of cells, per axis
            ex = max(0.0, (c0 + di) * h - sx, sx - (c0 + di + 1) * h)
            for dj in range(-1, 2):
                ey = max(0.0, (c1 + dj) * h - sy, sy - (c1 + dj + 1) * h)
                if ex * ex + ey * ey > d2:
                    continue
                for dk in range(-1, 2):
                    ez = max(0.0, (c2 + dk) * h - sz, sz - (c2 + dk + 1) * h)
                    if ex * ex + ey * ey + ez * ez > d2:
                        continue  # the ball does not reach this cell
                    b = _cell_hash(c0 + di, c1 + dj, c2 + dk, mask)
                    if bstamp[b] == p:  # two cells hashed to one bucket: visit it once (so each vertex once)
                        continue
                    bstamp[b] = p
                    for e in range(start[b], start[b + 1]):
                        dx = spos[e, 0] - sx
                        dy = spos[e, 1] - sy
                        dz = spos[e, 2] - sz
                        if dx * dx + dy * dy + dz * dz <= d2:
                            u = order[e]
                            k = vm_n[u]
                            if k >= ncol:
                                return -1
                            vm_part[u, k] = p
                            vm_n[u] = k + 1
                            cx += spos[e, 0]
                            cy += spos[e, 1]
                            cz += spos[e, 2]
                            m += 1
        centroid[p, 0] = cx / m
        centroid[p, 1] = cy / m
        centroid[p, 2] = cz / m
        count[p] = m
        p += 1
    for v in range(n):
        for k in range(vm_n[v]):
            q = vm_part[v, k]
            dx = pos[v, 0] - centroid[q, 0]
            dy = pos[v, 1] - centroid[q, 1]
            dz = pos[v, 2] - centroid[q, 2]
            vm_raw[v, k] = membership_weight(np.sqrt(dx * dx + dy * dy + dz * dz), d)
    return p


def referenced_vertices(face_vert: np.ndarray, face_alive: np.ndarray, vertex_count: int) -> np.ndarray:
    """How many live face corners reference each vertex slot (int32, vertex_count)."""
    ref = np.zeros(vertex_count, np.int32)
    np.add.at(ref, face_vert[face_alive[: len(face_vert)]].ravel(), 1)
    return ref


class Decomposition:
    """The result of :func:`decompose`: vertex-major memberships plus per-particle seeds, centroids, counts."""

    def __init__(self, d, vm_part, vm_n, vm_raw, seeds, centroid, count):
        self.d = d
        self.vm_part, self.vm_n, self.vm_raw = vm_part, vm_n, vm_raw
        self.seeds, self.centroid, self.count = seeds, centroid, count
        self._vm_w = None

    @property
    def vm_w(self) -> np.ndarray:
        """The weights renormalised to sum to 1 per vertex (columns [0, vm_n) of each row)."""
        if self._vm_w is None:
            cols = np.arange(self.vm_raw.shape[1])
            raw = np.where(cols < self.vm_n[:, None], self.vm_raw, 0.0)
            total = raw.sum(axis=1, keepdims=True)
            self._vm_w = np.divide(raw, total, out=np.zeros_like(raw), where=total > 0)
        return self._vm_w

    @property
    def particle_count(self) -> int:
        return len(self.seeds)

    def members(self) -> list[np.ndarray]:
        """Each particle's member vertex slots, ascending (for inspection and tests)."""
        n = self.vm_n
        v = np.repeat(np.arange(len(n)), n)
        cols = np.concatenate([np.arange(k) for k in n]) if len(n) else np.zeros(0, np.int64)
        p = self.vm_part[v, cols]
        order = np.lexsort((v, p))
        bounds = np.searchsorted(p[order], np.arange(self.particle_count + 1))
        return [v[order[bounds[i]: bounds[i + 1]]] for i in range(self.particle_count)]

    def to_json(self) -> dict:
        return {"d": self.d, "particles": [
            {"seed": int(s), "centroid": [float(c) for c in self.centroid[i]], "members": m.tolist()}
            for i, (s, m) in enumerate(zip(self.seeds, self.members()))]}


#: how many cells of d the farthest vertex may lie from the origin: the grid's cell numbers stay exact integers
MAX_CELLS = 2.0 ** 40


def check_range(pos: np.ndarray, d) -> None:
    """ValueError unless ``d`` is a particle range the decomposition of vertices ``pos`` can use: finite, > 0,
    and no vertex more than MAX_CELLS ranges from the origin (a range of 1e-160 m on a tissue a metre across
    numbers its cells beyond any integer)."""
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"particle range d must be a finite number > 0, got {d!r}")
    far = float(np.abs(pos).max()) if len(pos) else 0.0
    if far / d > MAX_CELLS:
        raise ValueError(f"particle range d = {d:g} m is too small for this tissue (a vertex lies {far:g} m from "
                         f"the origin): at least {far / MAX_CELLS:.3g} m")


def decompose(pos: np.ndarray, use: np.ndarray, d: float, columns: int = INITIAL_COLUMNS) -> Decomposition:
    """Greedy range-d decomposition of the vertices ``pos[use]`` (see the module docstring)."""
    pos = np.ascontiguousarray(pos, np.float64)
    use = np.ascontiguousarray(use, np.bool_)
    check_range(pos[use], d)
    n = len(pos)
    max_particles = max(16, int(use.sum()))
    while True:
        vm_part = np.empty((n, columns), np.int32)
        vm_n = np.empty(n, np.int32)
        vm_raw = np.empty((n, columns))  # only columns [0, vm_n) are ever read
        seeds = np.empty(max_particles, np.int64)
        centroid = np.empty((max_particles, 3))
        count = np.empty(max_particles, np.int64)
        np_ = decompose_kernel(pos, use, float(d), vm_part, vm_n, vm_raw, seeds, centroid, count)
        if np_ >= 0:
            break
        columns *= 2
    return Decomposition(float(d), vm_part, vm_n, vm_raw, seeds[:np_], centroid[:np_], count[:np_])
