"""The built-in default tissue: a closed slab of skin, generated in code so no file is needed.

The slab is a box surface, ``size`` metres (x, y, z; z up, the top at z = 0), every side a regular grid whose
quads are split along alternating diagonals. Vertices are welded, so the surface is closed and 2-manifold.
With the default resolution it has a few thousand vertices and edges of about 3 mm on the top.
"""

from __future__ import annotations

import numpy as np

DEFAULT_SIZE = (0.12, 0.08, 0.015)
DEFAULT_CELLS = (40, 27, 4)


def _grid(nu, nv):
    """Faces of an (nu+1) x (nv+1) grid of vertex indices, diagonals alternating for isotropy."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = i * (nv + 1) + j
    b = a + (nv + 1)
    c = b + 1
    d = a + 1
    flip = ((i + j) % 2).astype(bool)
    t1 = np.where(flip[..., None], np.stack([a, b, d], -1), np.stack([a, b, c], -1))
    t2 = np.where(flip[..., None], np.stack([b, c, d], -1), np.stack([a, c, d], -1))
    return np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])


def slab(size=DEFAULT_SIZE, cells=DEFAULT_CELLS) -> tuple[np.ndarray, np.ndarray]:
    """A closed, welded box surface. Returns (vertex_pos float64 (n, 3), face_vert int64 (m, 3)), outward
    counter-clockwise faces, the top face at z = 0 and the box centred on x = y = 0."""
    sx, sy, sz = (float(s) for s in size)
    nx, ny, nz = (int(c) for c in cells)
    if min(sx, sy, sz) <= 0 or min(nx, ny, nz) < 1:
        raise ValueError(f"slab size and cells must be positive, got size={size}, cells={cells}")
    lo = np.array([-sx / 2, -sy / 2, -sz])
    ext = np.array([sx, sy, sz])
    pos, faces = [], []
    count = 0
    # (axis held fixed, its value 0/1, the two running axes, their cell counts), outward orientation
    sides = [(2, 1, 0, 1), (2, 0, 1, 0), (1, 0, 2, 0), (1, 1, 0, 2), (0, 0, 1, 2), (0, 1, 2, 1)]
    cell = {0: nx, 1: ny, 2: nz}
    for axis, value, ua, va in sides:
        nu, nv = cell[ua], cell[va]
        u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
        p = np.zeros((nu + 1, nv + 1, 3))
        p[..., axis] = value
        p[..., ua] = u
        p[..., va] = v
        pos.append(lo + p.reshape(-1, 3) * ext)
        faces.append(_grid(nu, nv) + count)
        count += (nu + 1) * (nv + 1)
    pos = np.concatenate(pos)
    faces = np.concatenate(faces)
    # weld the shared box edges: grid coordinates are exact multiples, so round to a fine lattice
    key = np.round((pos - lo) / ext * np.array([nx, ny, nz]) * 2).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    pos = pos[first]
    faces = inverse.reshape(-1)[faces]
    # orient every face outward (the box is convex: the normal must point away from the centre)
    tri = pos[faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = tri.mean(axis=1) - (lo + ext / 2)
    flip = np.einsum("ij,ij->i", nrm, out) < 0
    faces[flip] = faces[flip][:, ::-1]
    return pos, faces
