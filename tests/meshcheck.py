"""Shared test helpers: meshes built in code, strokes, and the geometric invariants every tear must keep."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from lacero_server.mesh.tissue import TissueMesh
from lacero_server.tear.engine import BladeSample, TearEngine

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"


def shared_model(name: str) -> Path:
    path = MODELS / name
    if not path.is_file():
        pytest.skip(f"{path} not found: the shared test models are not beside this checkout")
    return path


# -- meshes --------------------------------------------------------------------------------------------------


def icosphere(subdivisions=3, radius=0.05):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices), np.asarray(m.faces)


def sheet(nx=30, ny=20, size=(0.1, 0.06)):
    """An open flat sheet in z = 0 (one layer), counter-clockwise seen from +z."""
    xs = np.linspace(-size[0] / 2, size[0] / 2, nx + 1)
    ys = np.linspace(-size[1] / 2, size[1] / 2, ny + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pos = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    a = (i * (ny + 1) + j).ravel()
    b, c, d = a + ny + 1, a + ny + 2, a + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return pos, faces


def thin_sheet(thickness=0.002):
    """A closed two-sided thin plate (like an ear): a box 10 x 6 cm, 2 mm thick."""
    from lacero_server.mesh.default_tissue import slab
    return slab(size=(0.1, 0.06, thickness), cells=(30, 18, 1))


def creased():
    """A closed shape with sharp creases: a box whose corner vertices are shared by faces at 90 degrees."""
    m = trimesh.creation.box(extents=(0.06, 0.04, 0.03))
    m = m.subdivide().subdivide().subdivide()
    return np.asarray(m.vertices), np.asarray(m.faces)


# -- strokes -------------------------------------------------------------------------------------------------


def vertical_stroke(path_xy, z_tip, length, z_axis=2):
    """Blade samples standing along +z (or another axis) with their tips at ``z_tip`` along a 2-D path."""
    out = []
    for x, y in path_xy:
        tip = np.zeros(3)
        others = [k for k in range(3) if k != z_axis]
        tip[others[0]], tip[others[1]], tip[z_axis] = x, y, z_tip
        end = tip.copy()
        end[z_axis] += length
        out.append(BladeSample(tip, end, True))
    return out


def line(a, b, step):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
    return [tuple(a + (b - a) * i / n) for i in range(n + 1)]


def tear(pos, faces, samples, width=0.0, corner_attr=None):
    mesh = TissueMesh(pos, faces, corner_attr)
    engine = TearEngine(mesh, width=width)
    records = [engine.step(s).record for s in samples]
    return mesh, engine, records


# -- invariants ----------------------------------------------------------------------------------------------


def live(mesh: TissueMesh):
    faces = mesh.alive_faces()
    return mesh.vertex_pos[: mesh.vertex_count], mesh.face_vert[faces].astype(np.int64)


def edge_counts(faces):
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    return uniq, count


def triangle_min_angles_deg(t):
    """The smallest angle of each triangle of corners ``t`` (n, 3, 3), in degrees (0 at a corner with an edge of
    zero length)."""
    out = []
    for i in range(3):
        u = t[:, (i + 1) % 3] - t[:, i]
        v = t[:, (i + 2) % 3] - t[:, i]
        den = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
        c = np.divide(np.einsum("ij,ij->i", u, v), den, out=np.ones(len(t)), where=den > 0)
        out.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return np.min(out, axis=0)


def sliver_count(pos, faces) -> int:
    """Faces with an angle under 1 degree (the tear's quality contract counts these)."""
    return triangle_slivers(np.asarray(pos, float)[np.asarray(faces)])


def triangle_slivers(t) -> int:
    """How many triangles of corners ``t`` (n, 3, 3) have an angle under 1 degree."""
    return int((triangle_min_angles_deg(np.asarray(t, float)) < 1.0).sum())


def isolated_face_count(faces) -> int:
    """Faces that share no edge with another face (afloat on their own)."""
    e = np.sort(np.asarray(faces)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, inverse, count = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    return int((count[inverse.reshape(-1, 3)] == 1).all(axis=1).sum())


def boundary_edge_count(faces):
    _, count = edge_counts(faces)
    return int((count == 1).sum())


def assert_valid(mesh: TissueMesh, pos_in, faces_in, extent=None, new_slivers=0):
    """The invariants of any torn mesh against its input.

    ``new_slivers`` is how many more faces with an angle under 1 degree than the input had are tolerated: 0,
    the contract, which every test asks for now; a test that passes more must say why.
    """
    pos, faces = live(mesh)
    assert len(faces) > 0
    assert faces.min() >= 0 and faces.max() < mesh.vertex_count, "a face refers to a vertex slot not in use"
    assert np.isfinite(pos[np.unique(faces)]).all(), "NaN or infinity in a used vertex"
    assert (faces[:, 0] != faces[:, 1]).all() and (faces[:, 1] != faces[:, 2]).all() \
        and (faces[:, 0] != faces[:, 2]).all(), "a face repeats a vertex"
    uniq, count = edge_counts(faces)
    assert count.max() <= 2, f"{(count > 2).sum()} edges have more than two faces"
    # consistent orientation: an edge with two faces is used once in each direction
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, dcount = np.unique(directed, axis=0, return_counts=True)
    assert dcount.max() == 1, "two faces use the same directed edge: orientation flipped"
    ext = extent or float((pos_in.max(0) - pos_in.min(0)).max())
    t = pos[faces]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    assert area.min() > 1e-12 * ext * ext, "a face has zero area"
    slivers_in, slivers_out = sliver_count(pos_in, faces_in), sliver_count(pos, faces)
    assert slivers_out <= slivers_in + new_slivers, \
        f"{slivers_out} faces with an angle under 1 degree (input had {slivers_in})"
    return pos, faces


def assert_original_vertices_unmoved(mesh: TissueMesh, pos_in):
    n = len(pos_in)
    assert np.array_equal(mesh.vertex_pos[:n], np.asarray(pos_in, float)), "a width-0 tear moved a vertex"
