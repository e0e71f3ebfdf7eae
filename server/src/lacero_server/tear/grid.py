"""A hashed uniform grid of face bounding boxes, so a tear step only looks at faces near the blade.

Each face is entered in every cell its bounding box overlaps. Cells hash into a fixed table of buckets with
chained entries in flat arrays, so a query costs in proportion to the cells it covers and the faces in them,
not to the mesh; cells beyond every face entered are not looked at (a blade may reach far past the tissue).
Faces that die stay in their chains until the next rebuild and are filtered out at query time (alive mask and
an exact box test); new faces are appended between steps. When the entry pool is full the grid rebuilds itself
from the alive faces.
"""

from __future__ import annotations

import numpy as np
from numba import njit

@njit(cache=True, nogil=True)
def _bucket(i, j, k, nbuckets):
    h = (i * 73856093) ^ (j * 19349663) ^ (k * 83492791)
    return h % nbuckets


@njit(cache=True, nogil=True)
def _cell(x, inv_cell):
    """The index of the cell that holds offset x from the grid's origin (clamped far beyond any tissue, where a
    query box may reach: a float past int64's range does not convert)."""
    return np.int64(np.floor(min(max(x * inv_cell, -1e18), 1e18)))


@njit(cache=True, nogil=True)
def grid_insert(vertex_pos, face_vert, faces, origin, inv_cell, head, entry_face, entry_next, nentries, cells):
    """Enter ``faces`` into the grid. Returns the new entry count, or -1 if the entry pool is full. ``cells``
    (int64 (2, 3): lowest and highest cell index per axis of any face entered so far) grows to take them in."""
    nb = head.shape[0]
    n = nentries
    for q in range(faces.shape[0]):
        f = faces[q]
        lo0 = hi0 = vertex_pos[face_vert[f, 0], 0]
        lo1 = hi1 = vertex_pos[face_vert[f, 0], 1]
        lo2 = hi2 = vertex_pos[face_vert[f, 0], 2]
        for c in range(1, 3):
            v = face_vert[f, c]
            lo0 = min(lo0, vertex_pos[v, 0])
            hi0 = max(hi0, vertex_pos[v, 0])
            lo1 = min(lo1, vertex_pos[v, 1])
            hi1 = max(hi1, vertex_pos[v, 1])
            lo2 = min(lo2, vertex_pos[v, 2])
            hi2 = max(hi2, vertex_pos[v, 2])
        i0 = _cell(lo0 - origin[0], inv_cell)
        i1 = _cell(hi0 - origin[0], inv_cell)
        j0 = _cell(lo1 - origin[1], inv_cell)
        j1 = _cell(hi1 - origin[1], inv_cell)
        k0 = _cell(lo2 - origin[2], inv_cell)
        k1 = _cell(hi2 - origin[2], inv_cell)
        cells[0, 0] = min(cells[0, 0], i0)
        cells[1, 0] = max(cells[1, 0], i1)
        cells[0, 1] = min(cells[0, 1], j0)
        cells[1, 1] = max(cells[1, 1], j1)
        cells[0, 2] = min(cells[0, 2], k0)
        cells[1, 2] = max(cells[1, 2], k1)
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                for k in range(k0, k1 + 1):
                    if n >= entry_face.shape[0]:
                        return -1
                    b = _bucket(i, j, k, nb)
                    entry_face[n] = f
                    entry_next[n] = head[b]
                    head[b] = n
                    n += 1
    return n


@njit(cache=True, nogil=True)
def grid_query(vertex_pos, face_vert, face_alive, lo, hi, origin, inv_cell, head, entry_face, entry_next,
               stamp, stamp_value, out, slack, cells):
    """Alive faces whose bounding box meets the box [lo, hi]. Returns how many were written to ``out``
    (-1 if ``out`` is too small). ``stamp`` (one int per face slot) marks faces already seen in this query.
    ``slack`` widens the cells searched (not the box test): faces whose vertices moved up to that far since
    they were entered are still found. Only the cells within ``cells`` (see :func:`grid_insert`) are looked
    at: no face was entered beyond them (a blade reaching far past the tissue costs nothing there).
    """
    nb = head.shape[0]
    n = 0
    if cells[0, 0] > cells[1, 0]:
        return n  # nothing entered
    i0 = max(cells[0, 0], _cell(lo[0] - slack - origin[0], inv_cell))
    i1 = min(cells[1, 0], _cell(hi[0] + slack - origin[0], inv_cell))
    j0 = max(cells[0, 1], _cell(lo[1] - slack - origin[1], inv_cell))
    j1 = min(cells[1, 1], _cell(hi[1] + slack - origin[1], inv_cell))
    k0 = max(cells[0, 2], _cell(lo[2] - slack - origin[2], inv_cell))
    k1 = min(cells[1, 2], _cell(hi[2] + slack - origin[2], inv_cell))
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            for k in range(k0, k1 + 1):
                e = head[_bucket(i, j, k, nb)]
                while e >= 0:
                    f = entry_face[e]
                    e = entry_next[e]
                    if stamp[f] == stamp_value or not face_alive[f]:
                        continue
                    stamp[f] = stamp_value
                    inside = True
                    for a in range(3):
                        flo = min(vertex_pos[face_vert[f, 0], a],
                                  min(vertex_pos[face_vert[f, 1], a], vertex_pos[face_vert[f, 2], a]))
                        fhi = max(vertex_pos[face_vert[f, 0], a],
                                  max(vertex_pos[face_vert[f, 1], a], vertex_pos[face_vert[f, 2], a]))
                        if fhi < lo[a] or flo > hi[a]:
                            inside = False
                            break
                    if not inside:
                        continue
                    if n >= out.shape[0]:
                        return -1
                    out[n] = f
                    n += 1
    return n


def _no_cells() -> np.ndarray:
    """The cell range of a grid with no face in it (lowest above highest)."""
    lim = np.iinfo(np.int64)
    return np.array([[lim.max] * 3, [lim.min] * 3], np.int64)


class FaceGrid:
    """Spatial index of a mesh's faces. The caller keeps it current with :meth:`insert` after each change."""

    def __init__(self, vertex_pos, face_vert, face_alive, cell: float):
        if not cell > 0.0:
            raise ValueError(f"cell must be positive, got {cell!r}")
        self.base_cell = float(cell)  # what every rebuild starts from (see rebuild)
        self.cell = self.base_cell
        self.inv_cell = 1.0 / self.cell
        self.origin = np.zeros(3)
        self._stamp_value = 0
        self.rebuild(vertex_pos, face_vert, face_alive)

    def rebuild(self, vertex_pos, face_vert, face_alive) -> None:
        """Enter every alive face afresh (reusing the tables when they are big enough: an animated tissue is
        re-entered often)."""
        faces = np.flatnonzero(face_alive).astype(np.int32)
        nbuckets = max(1024, 1 << int(np.ceil(np.log2(max(2 * len(faces), 2)))))
        if getattr(self, "head", None) is not None and len(self.head) == nbuckets:
            self.head.fill(-1)
        else:
            self.head = np.full(nbuckets, -1, np.int64)
        cap = max(4096, 16 * len(faces))
        if getattr(self, "entry_face", None) is None or len(self.entry_face) < cap:
            self.entry_face = np.empty(cap, np.int32)
            self.entry_next = np.empty(cap, np.int64)
        self.nentries = 0
        self.cells = _no_cells()
        if getattr(self, "stamp", None) is None or len(self.stamp) < face_vert.shape[0]:
            self.stamp = np.zeros(face_vert.shape[0], np.int64)
            self._stamp_value = 0
        self.cell, self.inv_cell = self.base_cell, 1.0 / self.base_cell
        n = grid_insert(vertex_pos, face_vert, faces, self.origin, self.inv_cell, self.head,
                        self.entry_face, self.entry_next, 0, self.cells)
        if n < 0:  # very large faces relative to the cell: grow the pool and try once more
            cap = len(self.entry_face)
            self.entry_face = np.empty(cap * 8, np.int32)
            self.entry_next = np.empty(cap * 8, np.int64)
        for _ in range(64):  # 4^64 base cells hold any finite mesh
            if n >= 0:
                break
            # still too many: the faces were stretched far (a huge collider or probe pushed the tissue away).
            # Coarser cells hold them; the next rebuild starts from the base cell again
            self.head[:] = -1
            self.cells = _no_cells()
            n = grid_insert(vertex_pos, face_vert, faces, self.origin, self.inv_cell, self.head,
                            self.entry_face, self.entry_next, 0, self.cells)
            if n < 0:
                self.cell *= 4.0
                self.inv_cell = 1.0 / self.cell
        if n < 0:
            raise ValueError("mesh faces are too large for any grid cell (are its positions finite?)")
        self.nentries = n

    def insert(self, vertex_pos, face_vert, face_alive, faces) -> None:
        n = grid_insert(vertex_pos, face_vert, faces, self.origin, self.inv_cell, self.head,
                        self.entry_face, self.entry_next, self.nentries, self.cells)
        self.entered(n, vertex_pos, face_vert, face_alive)

    def entered(self, n: int, vertex_pos, face_vert, face_alive) -> None:
        """Take the result ``n`` of a :func:`grid_insert` into this grid's tables (the caller's, or one made in
        another compiled call, as the tear engine's): the new entry count, or -1 (the pool was full: rebuild).
        The query stamps grow with the face arrays."""
        if len(self.stamp) < face_vert.shape[0]:
            grown = np.zeros(face_vert.shape[0], np.int64)
            grown[: len(self.stamp)] = self.stamp
            self.stamp = grown
        if n < 0:
            self.rebuild(vertex_pos, face_vert, face_alive)
        else:
            self.nentries = n

    def next_stamp(self) -> int:
        """A stamp value no query has used yet (for a caller that runs :func:`grid_query` itself)."""
        self._stamp_value += 1
        return self._stamp_value

    def query(self, vertex_pos, face_vert, face_alive, lo, hi, out, slack: float = 0.0) -> int:
        """Write the alive faces whose bounding box meets [lo, hi] into ``out``; return their count. ``slack``:
        how far vertices may have moved since their faces were entered."""
        return grid_query(vertex_pos, face_vert, face_alive, lo, hi, self.origin, self.inv_cell, self.head,
                          self.entry_face, self.entry_next, self.stamp, self.next_stamp(), out, float(slack),
                          self.cells)
