"""Tissue mesh state: a welded triangle mesh as struct-of-arrays with spare capacity.

Topology is welded (one vertex per position), so UV seams and normal creases are not tears. Attributes that a
file splits vertices for (normals, UVs, skin weights, colours) live per face corner: ``corner_attr[name]`` has
shape (face_capacity, 3, k). Faces have an alive mask and a free list; vertices are never freed (a vertex that
no face references is simply not drawn). The state changes only by applying a
:class:`~lacero_protocol.change.ChangeRecord`: :meth:`TissueMesh.apply`, or the tear engine's one compiled
commit of the records it makes (the same :func:`apply_kernel`, then :meth:`TissueMesh.applied`). Applying a
record also interpolates every corner attribute of new faces with the record's barycentric coordinates; skin
influences are kept per vertex (a new vertex's from its first written corner, and every written corner takes
its vertex's). Every change bumps ``version``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from lacero_protocol.change import ChangeRecord

#: corner attributes interpolated and then renormalised to unit length
UNIT_ATTRIBUTES = frozenset({"normal"})
#: skin influences: joint indices and weights, 4 per corner, merged by joint and kept to the 4 largest
SKIN_JOINTS = "joints"
SKIN_WEIGHTS = "weights"


class TissueMesh:
    """A welded triangle mesh with per-corner attributes.

    Attributes:
        vertex_pos: float64 (vertex_capacity, 3); rows ``[0, vertex_count)`` are in use.
        face_vert: int32 (face_capacity, 3); rows with ``face_alive`` set are faces.
        face_alive: bool (face_capacity,).
        corner_attr: dict name -> float array (face_capacity, 3, k).
        version: topology version, bumped by every change.
        free_stack, nfree: face slots freed by earlier changes, ``free_stack[:nfree]`` (an entry whose slot is
            alive again is skipped lazily); read and written by :func:`reserve_kernel` and :func:`apply_kernel`.
    """

    def __init__(self, vertex_pos, face_vert, corner_attr=None, spare: float = 1.0):
        vertex_pos = np.asarray(vertex_pos, np.float64)
        face_vert = np.asarray(face_vert)
        if vertex_pos.ndim != 2 or vertex_pos.shape[1] != 3 or len(vertex_pos) == 0:
            raise ValueError(f"vertex_pos must have shape (n, 3) with n > 0, got {vertex_pos.shape}")
        if face_vert.ndim != 2 or face_vert.shape[1] != 3 or len(face_vert) == 0:
            raise ValueError(f"face_vert must have shape (m, 3) with m > 0, got {face_vert.shape}")
        if not np.isfinite(vertex_pos).all():
            raise ValueError("vertex_pos contains NaN or infinity")
        if face_vert.min() < 0 or face_vert.max() >= len(vertex_pos):
            raise ValueError("face_vert refers to a vertex that does not exist")
        nv, nf = len(vertex_pos), len(face_vert)
        vcap = max(16, int(nv * (1.0 + spare)))
        fcap = max(16, int(nf * (1.0 + spare)))
        self.vertex_pos = np.zeros((vcap, 3))
        self.vertex_pos[:nv] = vertex_pos
        self.vertex_count = nv
        self.face_vert = np.zeros((fcap, 3), np.int32)
        self.face_vert[:nf] = face_vert
        self.face_alive = np.zeros(fcap, np.bool_)
        self.face_alive[:nf] = True
        self.face_high = nf  # slots [face_high, capacity) have never been used
        self.free_stack = np.empty(max(16, fcap // 8), np.int32)
        self.nfree = 0
        self.corner_attr: dict[str, np.ndarray] = {}
        for name, values in (corner_attr or {}).items():
            values = np.asarray(values)
            if values.ndim == 2:
                values = values[:, :, None]
            if values.shape[:2] != (nf, 3):
                raise ValueError(f"corner attribute {name!r} must have shape ({nf}, 3, k), got {values.shape}")
            arr = np.zeros((fcap,) + values.shape[1:], values.dtype)
            arr[:nf] = values
            self.corner_attr[name] = arr
        # skin influences per vertex (joints, weights), each vertex's from its first corner: a tear's corners at
        # a vertex take the vertex's own, so they agree (interpolating top-4 influences from different roots, or
        # extrapolating them, would not), and an input vertex keeps the input's
        self._skin = None
        if SKIN_JOINTS in self.corner_attr and SKIN_WEIGHTS in self.corner_attr:
            j, w = self.corner_attr[SKIN_JOINTS], self.corner_attr[SKIN_WEIGHTS]
            if j.shape[2] != 4 or w.shape[2] != 4:
                raise ValueError(f"skin joints and weights must have 4 influences per corner, got {j.shape[2]} and "
                                 f"{w.shape[2]}")
            self._skin = (np.zeros((vcap, 4), j.dtype), np.zeros((vcap, 4), w.dtype))
            flat = self.face_vert[:nf].ravel()
            slots, rows = np.unique(flat, return_index=True)  # the first corner of each vertex
            self._skin[0][slots] = j[:nf].reshape(-1, 4)[rows]
            self._skin[1][slots] = w[:nf].reshape(-1, 4)[rows]
        self.version = 0

    # -- capacity ------------------------------------------------------------------------------------------

    @property
    def vertex_capacity(self) -> int:
        return self.vertex_pos.shape[0]

    @property
    def face_capacity(self) -> int:
        return self.face_vert.shape[0]

    @property
    def face_count(self) -> int:
        return int(self.face_alive[: self.face_high].sum())

    def _grow_vertices(self, needed: int) -> None:
        cap = max(needed, 2 * self.vertex_capacity)
        old = self.vertex_capacity
        grown = np.zeros((cap, 3))
        grown[:old] = self.vertex_pos
        self.vertex_pos = grown
        if self._skin is not None:
            self._skin = tuple(np.concatenate([a, np.zeros((cap - old, 4), a.dtype)]) for a in self._skin)

    def _grow_faces(self, needed: int) -> None:
        cap = max(needed, 2 * self.face_capacity)
        old = self.face_capacity
        fv = np.zeros((cap, 3), np.int32)
        fv[:old] = self.face_vert
        fa = np.zeros(cap, np.bool_)
        fa[:old] = self.face_alive
        self.face_vert, self.face_alive = fv, fa
        for name, arr in self.corner_attr.items():
            g = np.zeros((cap,) + arr.shape[1:], arr.dtype)
            g[:old] = arr
            self.corner_attr[name] = g

    # -- slots ---------------------------------------------------------------------------------------------

    def reserve_vertices(self, n: int) -> np.ndarray:
        """Slots for ``n`` new vertices (appended; vertices are never freed)."""
        ids = np.arange(self.vertex_count, self.vertex_count + n, dtype=np.int32)
        return ids

    def reserve_faces(self, n: int, freed: np.ndarray) -> np.ndarray:
        """Slots for ``n`` new faces: first the slots ``freed`` by the same change, then old free slots, then
        fresh ones at the end."""
        out = np.empty(n, np.int32)
        self.nfree = reserve_kernel(np.ascontiguousarray(freed, np.int32), self.free_stack, self.nfree,
                                     self.face_alive, self.face_high, out)
        return out

    # -- change --------------------------------------------------------------------------------------------

    def apply(self, record: ChangeRecord) -> None:
        """Apply a change record: the only way the mesh changes."""
        # the topology as apply_topology has it (one compiled pass); removed slots that were not written again
        # go on the free stack. The kernel writes nothing while the arrays are too small for the record.
        c = np.ascontiguousarray
        rec = (c(record.vertex_ids, np.int32), c(record.vertex_pos, np.float64), c(record.face_removed, np.int32),
               c(record.face_ids, np.int32), c(record.face_vert, np.int32))
        self.make_room(0, 0, self.nfree + len(record.face_removed))
        while True:
            nfree, nv, nf = apply_kernel(*rec, self.vertex_pos, self.face_vert, self.face_alive, self.free_stack,
                                         self.nfree)
            if nfree >= 0:
                break
            self.make_room(nv, nf, 0)
        self.applied(record, nfree, nv, nf)

    def make_room(self, vertices: int, faces: int, free: int) -> None:
        """Grow the arrays to hold ``vertices`` vertex slots and ``faces`` face slots, and the free stack to hold
        ``free`` entries (doubling, so that growth is rare; nothing is lost)."""
        if vertices > self.vertex_capacity:
            self._grow_vertices(vertices)
        if faces > self.face_capacity:
            self._grow_faces(faces)
        if free > len(self.free_stack):
            grown = np.empty(2 * free, np.int32)
            grown[: self.nfree] = self.free_stack[: self.nfree]
            self.free_stack = grown

    def applied(self, record: ChangeRecord, nfree: int, nv: int, nf: int) -> None:
        """The rest of :meth:`apply` once ``record``'s topology is in the arrays, with :func:`apply_kernel`'s
        results (the free stack's new size, the vertex and face slots the record needs): the written faces'
        corner attributes and the counts. The tear engine applies its records' topology inside its own
        compiled call (:func:`~lacero_server.tear.engine.commit_kernel`, with :func:`apply_kernel`) and then
        calls this, so both take the same path."""
        if len(record.face_ids):
            # Attributes of written faces come from their roots as they were before the change (the topology
            # pass writes no attribute): float ones interpolated and written in one compiled pass each, the
            # others (skin influences, other types) interpolated first and then written.
            rest = {name: arr for name, arr in self.corner_attr.items() if not _in_place(name, arr)}
            new_attr = interpolate_corner_attributes(rest, record.face_root, record.face_bary) if rest else {}
            if len(rest) < len(self.corner_attr):  # the record's arrays as the kernel takes them, once
                root = np.ascontiguousarray(record.face_root, np.int64)
                bary = np.ascontiguousarray(record.face_bary)
                ids = np.ascontiguousarray(record.face_ids, np.int32)
                for name, arr in self.corner_attr.items():
                    if name not in rest:
                        corner_write_kernel(arr, root, bary, name in UNIT_ATTRIBUTES, ids)
            if self._skin is not None:
                self._skin_per_vertex(record, new_attr)
            for name, values in new_attr.items():
                self.corner_attr[name][record.face_ids] = values
        self.nfree = nfree
        self.vertex_count = max(self.vertex_count, nv)
        self.face_high = max(self.face_high, nf)
        self.version = record.version

    def skin_influences(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Each vertex slot's skin influences, (joints, weights) of shape (vertex_capacity, 4), or None for a
        tissue without them: the input's from each vertex's first corner, a tear's new vertex's from its first
        written corner. Every corner a tear writes carries its vertex's."""
        return self._skin

    def _skin_per_vertex(self, record: ChangeRecord, new_attr: dict) -> None:
        """A new vertex's influences are those interpolated at its first written corner (which lies in its
        root); every written corner then carries its vertex's influences."""
        vj, vw = self._skin
        fv = np.asarray(record.face_vert)
        if len(record.vertex_ids):
            is_new = np.zeros(self.vertex_capacity, np.bool_)
            is_new[record.vertex_ids] = True
            flat = fv.ravel()
            rows = np.flatnonzero(is_new[flat])
            slots, first = np.unique(flat[rows], return_index=True)
            rows = rows[first]
            vj[slots] = new_attr[SKIN_JOINTS].reshape(-1, 4)[rows]
            vw[slots] = new_attr[SKIN_WEIGHTS].reshape(-1, 4)[rows]
        new_attr[SKIN_JOINTS] = vj[fv]
        new_attr[SKIN_WEIGHTS] = vw[fv]

    # -- views ---------------------------------------------------------------------------------------------

    def alive_faces(self) -> np.ndarray:
        return np.flatnonzero(self.face_alive[: self.face_high]).astype(np.int32)

    def maker(self, keep=None):
        """A function that makes a fresh TissueMesh of this mesh as it is now (vertex slots, live faces, and the
        corner attributes named in ``keep``; None keeps them all): a session's tissue, made again on reset."""
        faces = self.alive_faces()
        pos, fv = self.vertex_pos[: self.vertex_count].copy(), self.face_vert[faces].copy()
        corner = {k: v[faces].copy() for k, v in self.corner_attr.items() if keep is None or k in keep}
        return lambda: TissueMesh(pos, fv, corner)

    def compact(self):
        """Positions, faces and corner attributes of the live mesh, with vertices renumbered densely.

        Returns ``(vertex_pos (n, 3), face_vert (m, 3), corner_attr {name: (m, 3, k)}, vertex_index (n,))``
        where ``vertex_index`` maps each compact vertex to its slot.
        """
        faces = self.alive_faces()
        fv = self.face_vert[faces]
        used, inverse = np.unique(fv.ravel(), return_inverse=True)
        return (self.vertex_pos[used].copy(), inverse.reshape(-1, 3).astype(np.int64),
                {k: v[faces].copy() for k, v in self.corner_attr.items()}, used)

    def extent(self) -> float:
        p = self.vertex_pos[: self.vertex_count]
        return float((p.max(axis=0) - p.min(axis=0)).max())


@njit(cache=True, nogil=True)
def reserve_kernel(freed, free, nfree, face_alive, face_high, out):
    """Fill ``out`` with face slots: ``freed`` first, then slots popped from the stack ``free[:nfree]`` (an
    entry whose slot is alive, or already taken here, is dropped), then fresh slots from ``face_high`` on.
    Returns the stack's new size."""
    n = out.shape[0]
    i = 0
    while i < n and i < freed.shape[0]:
        out[i] = freed[i]
        i += 1
    while i < n and nfree > 0:
        nfree -= 1
        f = free[nfree]
        if face_alive[f]:
            continue
        taken = False
        for j in range(i):
            if out[j] == f:
                taken = True
                break
        if not taken:
            out[i] = f
            i += 1
    fresh = face_high
    while i < n:
        out[i] = fresh
        fresh += 1
        i += 1
    return nfree


@njit(cache=True, nogil=True)
def apply_kernel(vertex_ids, new_pos, face_removed, face_ids, new_vert, vertex_pos, face_vert, face_alive, free,
                 nfree):
    """:func:`lacero_protocol.change.apply_topology` in one compiled pass, then every removed slot that was not
    written again pushed on the free stack ``free[:nfree]``. Returns (the stack's new size, vertex and face
    capacity the record needs); the size is -1, and nothing is written, when the arrays are too small."""
    nv = 0
    for v in vertex_ids:
        nv = max(nv, v + 1)
    nf = 0
    for f in face_ids:
        nf = max(nf, f + 1)
    if nv > vertex_pos.shape[0] or nf > face_vert.shape[0]:
        return -1, nv, nf
    for f in face_removed:
        face_alive[f] = False
    for i in range(vertex_ids.shape[0]):
        for k in range(3):
            vertex_pos[vertex_ids[i], k] = new_pos[i, k]
    for i in range(face_ids.shape[0]):
        f = face_ids[i]
        for k in range(3):
            face_vert[f, k] = new_vert[i, k]
        face_alive[f] = True
    for f in face_removed:
        if not face_alive[f]:
            free[nfree] = f
            nfree += 1
    return nfree, nv, nf


def interpolate_corner_attributes(corner_attr: dict, face_root: np.ndarray, face_bary: np.ndarray) -> dict:
    """Corner attributes of faces cut from ``face_root`` with corner coordinates ``face_bary`` (m, 3, 3)."""
    out = {}
    root = np.ascontiguousarray(face_root, np.int64)
    bary = np.ascontiguousarray(face_bary, np.float64)
    for name, arr in corner_attr.items():
        if name in (SKIN_JOINTS, SKIN_WEIGHTS):
            continue
        if arr.dtype == np.float64 and arr.flags.c_contiguous:
            val = np.empty((len(root), 3, arr.shape[2]))
            corner_kernel(arr, root, bary, name in UNIT_ATTRIBUTES, val)
        else:
            val = interpolate_linear_reference(arr, root, bary, name in UNIT_ATTRIBUTES)
        out[name] = val.astype(arr.dtype)
    if SKIN_JOINTS in corner_attr and SKIN_WEIGHTS in corner_attr:
        out[SKIN_JOINTS], out[SKIN_WEIGHTS] = interpolate_skin(
            corner_attr[SKIN_JOINTS][face_root], corner_attr[SKIN_WEIGHTS][face_root], face_bary)
    return out


def _in_place(name: str, arr: np.ndarray) -> bool:
    """Whether corner attribute ``name`` is interpolated and written by :func:`corner_write_kernel`."""
    return name not in (SKIN_JOINTS, SKIN_WEIGHTS) and arr.dtype == np.float64 and arr.flags.c_contiguous


@njit(cache=True, nogil=True)
def corner_write_kernel(arr, root, bary, unit, face_ids):
    """:func:`corner_kernel`'s values written to ``arr[face_ids]``, every one read before any is written (a
    slot written may be another written face's root)."""
    val = np.empty((root.shape[0], 3, arr.shape[2]))
    corner_kernel(arr, root, bary, unit, val)
    for i in range(face_ids.shape[0]):
        f = face_ids[i]
        for c in range(3):
            for k in range(arr.shape[2]):
                arr[f, c, k] = val[i, c, k]


@njit(cache=True, nogil=True)
def corner_kernel(arr, root, bary, unit, out):
    """out[f, c] = sum_r bary[f, c, r] * arr[root[f], r] (then unit length when ``unit``)."""
    k = arr.shape[2]
    for f in range(root.shape[0]):
        src = root[f]
        for c in range(3):
            norm = 0.0
            for i in range(k):
                v = bary[f, c, 0] * arr[src, 0, i] + bary[f, c, 1] * arr[src, 1, i] + bary[f, c, 2] * arr[src, 2, i]
                out[f, c, i] = v
                norm += v * v
            if unit:
                norm = np.sqrt(norm)
                for i in range(k):
                    out[f, c, i] = out[f, c, i] / norm if norm > 0 else 0.0


def interpolate_linear_reference(arr, root, bary, unit: bool) -> np.ndarray:
    """The plain numpy twin of :func:`corner_kernel`."""
    val = np.einsum("mcr,mrk->mck", bary, arr[root].astype(np.float64))
    if unit:
        norm = np.linalg.norm(val, axis=-1, keepdims=True)
        val = np.divide(val, norm, out=np.zeros_like(val), where=norm > 0)
    return val


def interpolate_skin(joints, weights, bary):
    """Blend skin influences of the 3 root corners, merge equal joints, keep the 4 largest, renormalise.

    joints, weights: (m, 3, 4); bary: (m, 3, 3). Returns joints (m, 3, 4) and weights (m, 3, 4). The numba
    kernel :func:`skin_kernel` does it; :func:`interpolate_skin_reference` is its plain numpy twin."""
    m = len(bary)
    out_j = np.zeros((m, 3, 4), np.int64)
    out_w = np.zeros((m, 3, 4))
    skin_kernel(np.ascontiguousarray(joints, np.int64), np.ascontiguousarray(weights, np.float64),
                np.ascontiguousarray(bary, np.float64), out_j, out_w)
    return out_j.astype(joints.dtype), out_w.astype(weights.dtype)


@njit(cache=True, nogil=True)
def skin_kernel(joints, weights, bary, out_j, out_w):
    """For every written corner: the root corners' influences weighted by its barycentric coordinates, equal
    joints merged (first occurrence keeps the place), the 4 largest kept (ties: the earlier), renormalised."""
    cj = np.empty(12, np.int64)
    cw = np.empty(12)
    for f in range(bary.shape[0]):
        for c in range(3):
            n = 0
            for r in range(3):
                b = bary[f, c, r]
                for k in range(4):
                    w = b * weights[f, r, k]
                    j = joints[f, r, k]
                    found = -1
                    for q in range(n):
                        if cj[q] == j:
                            found = q
                            break
                    if found >= 0:
                        cw[found] += w
                    else:
                        cj[n] = j
                        cw[n] = w
                        n += 1
            total = 0.0
            for k in range(4):
                best = -1
                for q in range(n):
                    if cw[q] >= 0.0 and (best < 0 or cw[q] > cw[best]):
                        best = q
                if best < 0 or cw[best] <= 0.0:
                    out_j[f, c, k] = 0
                    out_w[f, c, k] = 0.0
                    continue
                out_j[f, c, k] = cj[best]
                out_w[f, c, k] = cw[best]
                total += cw[best]
                cw[best] = -1.0
            for k in range(4):
                out_w[f, c, k] = out_w[f, c, k] / total if total > 0 else 0.0
                if out_w[f, c, k] == 0.0:
                    out_j[f, c, k] = 0


def interpolate_skin_reference(joints, weights, bary):
    """Blend skin influences of the 3 root corners, merge equal joints, keep the 4 largest, renormalise.

    joints, weights: (m, 3, 4); bary: (m, 3, 3). Returns joints (m, 3, 4) and weights (m, 3, 4).
    """
    m = len(bary)
    # (m, corner, root corner, influence) candidate weights
    cand_w = bary[:, :, :, None] * weights[:, None, :, :].astype(np.float64)
    cand_j = np.broadcast_to(joints[:, None, :, :], cand_w.shape)
    cand_w = cand_w.reshape(m, 3, 12)
    cand_j = cand_j.reshape(m, 3, 12).astype(np.int64)
    # merge equal joints: sum weights of equal joint ids
    same = cand_j[:, :, :, None] == cand_j[:, :, None, :]
    merged = (same * cand_w[:, :, None, :]).sum(axis=-1)
    first = np.argmax(same, axis=-1) == np.arange(12)  # keep the first occurrence of each joint
    merged = np.where(first, merged, -1.0)
    order = np.argsort(-merged, axis=-1, kind="stable")[:, :, :4]
    top_w = np.take_along_axis(merged, order, axis=-1).clip(min=0.0)
    top_j = np.take_along_axis(cand_j, order, axis=-1)
    total = top_w.sum(axis=-1, keepdims=True)
    top_w = np.divide(top_w, total, out=np.zeros_like(top_w), where=total > 0)
    top_j = np.where(top_w > 0, top_j, 0)
    return top_j.astype(joints.dtype), top_w.astype(weights.dtype)
