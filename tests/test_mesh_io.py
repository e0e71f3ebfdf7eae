"""Mesh files: welding seams for topology, and scene files written back in their own frame and structure."""

from __future__ import annotations

import json

import numpy as np
import trimesh

from lacero_server.cli import main
from lacero_server.mesh.io import load_mesh, save_mesh
from meshcheck import edge_counts, live


def _gesture(path, pts, blade, q=(0.7071068, 0.0, 0.0, 0.7071068)):
    lines = [json.dumps({"format": "lacero-gesture", "version": 1, "tool": {"kind": "scalpel", "blade_length": blade}})]
    for i, p in enumerate(pts):
        lines.append(json.dumps({"t": i / 90, "p": list(map(float, p)), "q": list(q), "active": True}))
    path.write_text("\n".join(lines) + "\n")


def test_stl_corners_are_welded_so_a_closed_box_has_no_border(tmp_path):
    box = trimesh.creation.box(extents=(0.04, 0.03, 0.02)).subdivide()
    path = tmp_path / "box.stl"
    box.export(path)  # STL splits every corner
    loaded = load_mesh(path)
    _, faces = live(loaded.mesh)
    _, count = edge_counts(faces)
    assert (count == 2).all()
    assert loaded.mesh.vertex_count == len(np.unique(box.vertices, axis=0))


def test_uv_seams_are_welded_for_topology_and_kept_in_the_output(tmp_path):
    sphere = trimesh.creation.uv_sphere(radius=0.05, count=[16, 16])
    uv = np.stack([np.arctan2(sphere.vertices[:, 1], sphere.vertices[:, 0]), sphere.vertices[:, 2]], 1)
    # split one meridian into two copies with different UVs: a seam
    seam = np.flatnonzero(np.isclose(sphere.vertices[:, 1], 0) & (sphere.vertices[:, 0] > 0))
    pos = np.concatenate([sphere.vertices, sphere.vertices[seam]])
    uv = np.concatenate([uv, uv[seam] + [2 * np.pi, 0]])
    faces = sphere.faces.copy()
    remap = {int(v): len(sphere.vertices) + i for i, v in enumerate(seam)}
    cen = sphere.vertices[faces].mean(axis=1)
    for f in np.flatnonzero(cen[:, 1] < 0):
        faces[f] = [remap.get(int(v), int(v)) for v in faces[f]]
    m = trimesh.Trimesh(pos, faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)
    src = tmp_path / "seam.ply"  # trimesh reads OBJ texture coordinates only with a material
    m.export(src)
    loaded = load_mesh(src)
    assert "uv" in loaded.mesh.corner_attr
    out = tmp_path / "out.ply"
    save_mesh(loaded, loaded.mesh, out)
    back = trimesh.load(out, process=False)
    # the seam's split vertices come back (same count of render vertices as the input)
    assert len(back.vertices) == len(trimesh.load(src, process=False).vertices)


def test_scene_is_torn_in_world_frame_and_written_back_in_node_frame(tmp_path):
    slab = trimesh.creation.box(extents=(0.1, 0.06, 0.01))
    slab = slab.subdivide().subdivide().subdivide()
    transform = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])  # node turns local +y to +z
    transform[:3, 3] = [0.5, 0.0, 0.2]
    local = slab.copy()
    local.apply_transform(trimesh.transformations.translation_matrix([0.5, 0.0, 0.2]))
    local.apply_transform(np.linalg.inv(transform))  # so that in world the slab lies flat at its place
    scene = trimesh.Scene()
    scene.add_geometry(local, node_name="tissue_node", geom_name="tissue", transform=transform)
    src = tmp_path / "scene.glb"
    scene.export(src)
    top = 0.005 + 0.2
    pts = [(0.5 + x, 0.0013, top - 0.003) for x in np.arange(-0.03, 0.0301, 0.002)]
    gesture = tmp_path / "g.jsonl"
    _gesture(gesture, pts, 0.02)
    out = tmp_path / "torn.glb"
    assert main(["tear", str(src), str(gesture), "--width", "0.003", "--out", str(out)]) == 0
    back = trimesh.load(out)
    assert list(back.graph.nodes_geometry) == ["tissue_node"]
    t_back, gname = back.graph["tissue_node"]
    assert np.allclose(t_back, transform)
    world = back.geometry[gname].copy()
    world.apply_transform(t_back)
    # in world, the gap is cut out of the top face around x = 0.5 +- 0.03, y = 0.0013 +- 0.0015
    cen = world.triangles_center
    top_faces = np.abs(cen[:, 2] - top) < 1e-6
    in_gap = top_faces & (np.abs(cen[:, 1] - 0.0013) < 0.0015) & (np.abs(cen[:, 0] - 0.5) < 0.03)
    assert not in_gap.any(), cen[in_gap]
    assert len(world.faces) > len(slab.faces)
    assert np.allclose(world.bounds, slab.bounds + [[0.5, 0, 0.2]], atol=1e-9)
