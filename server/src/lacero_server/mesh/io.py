"""Mesh files in and out: the only server module that imports trimesh.

Files split vertices at UV seams, normal creases, or (STL) at every corner. On load, vertices are welded by
exact position for topology, so a seam is not a tear, and the attributes the file had per vertex (normals,
UVs, colours) become per-corner attributes of the :class:`TissueMesh`. On save, vertices are split again
wherever their corners' attributes differ: the input's splits come back where they were, and the tear's own
splits are added.

A file with a scene graph (glb, gltf) is flattened into the scene's world frame (its rest pose, as trimesh
flattens it); a per-corner ``part`` attribute remembers which node each face came from, so the output is
written back in each node's own frame and the scene's structure.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .tissue import TissueMesh

if TYPE_CHECKING:
    import trimesh

# trimesh (0.4 s to import) is imported where a file is read or written, not with this module: a server that
# serves the default tissue, or has not been asked for a file yet, starts without it.

PART = "part"


class MeshError(ValueError):
    """A mesh file cannot be used; the message names the file and what is wrong."""


@dataclass
class LoadedMesh:
    mesh: TissueMesh
    path: Path
    scene: trimesh.Scene | None = None
    parts: list = field(default_factory=list)  # [(node name, geometry name, 4x4 transform, source mesh)]


def _corner_attributes(tm: trimesh.Trimesh) -> dict:
    import trimesh

    attrs = {}
    faces = tm.faces
    if "vertex_normals" in tm._cache:  # the file carried normals (trimesh would otherwise compute them)
        attrs["normal"] = np.asarray(tm.vertex_normals, np.float64)[faces]
    visual = tm.visual
    if isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None and len(visual.uv) == len(
            tm.vertices):
        attrs["uv"] = np.asarray(visual.uv, np.float64)[faces]
    elif getattr(visual, "kind", None) == "vertex":
        attrs["color"] = np.asarray(visual.vertex_colors, np.float64)[faces]
    return attrs


def weld(vertex_pos: np.ndarray, face_vert: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with exactly equal positions, keeping the file's vertex order (each welded vertex where
    its first copy was), so vertex-order rules such as the particles' greedy seeds see the file's order.
    Returns (welded positions, faces into them)."""
    uniq, first, inverse = np.unique(np.ascontiguousarray(vertex_pos), axis=0, return_index=True,
                                     return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    return uniq[order], rank[inverse.reshape(-1)][face_vert]


def load_mesh(path: str | Path) -> LoadedMesh:
    """Read any mesh file trimesh reads (obj, ply, stl, off, glb, ...) as a welded TissueMesh."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: " + ("not a mesh file (a folder, device or socket)" if path.exists() else
                                       "no such mesh file"))
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: the mesh file is empty")
    if path.suffix.lower() == ".off":
        check_off_counts(path)
    try:
        loaded = trimesh.load(str(path), process=False)
    except ImportError:  # trimesh reaches for optional decoders when a text file is not valid text
        raise MeshError(f"{path}: cannot read mesh (not a valid {path.suffix or 'mesh'} file)") from None
    except IndexError:  # trimesh's OBJ reader, on a face naming a vertex the file does not have
        raise MeshError(f"{path}: cannot read mesh (a face refers to a vertex the file does not have)") from None
    except Exception as exc:  # trimesh raises many kinds for unreadable input
        raise MeshError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    try:
        return _loaded_mesh(path, loaded)
    except MeshError:
        raise
    except Exception as exc:  # numpy and trimesh on malformed data that read without an error
        raise MeshError(f"{path}: cannot use mesh ({type(exc).__name__}: {exc})") from None


def check_off_counts(path: Path) -> None:
    """An OFF file must hold the vertices and faces its header counts: trimesh reads what is there, so a cut-off
    file would be torn as a smaller mesh without a word. (Binary OFF is left to trimesh.)"""
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise MeshError(f"{path}: cannot read mesh ({exc.strerror})") from None
    lines = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0][0].upper().endswith("OFF") or "BINARY" in (t.upper() for t in lines[0]):
        return
    counts, body = (lines[0][1:], lines[1:]) if len(lines[0]) > 1 else (lines[1] if len(lines) > 1 else [], lines[2:])
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise MeshError(f"{path}: the OFF header does not give the numbers of vertices and faces") from None
    if nv < 0 or nf < 0 or len(body) < nv + nf:
        raise MeshError(f"{path}: the OFF header counts {nv} vertices and {nf} faces, but the file holds "
                        f"{len(body)} vertex and face lines")
    for k, line in enumerate(body[: nv + nf]):  # a file cut off inside a line: a line short of its numbers
        if k < nv:
            short = len(line) < 3
        else:
            short = not line[0].isdigit() or len(line) < 1 + int(line[0])
        if short:
            what = f"vertex {k}" if k < nv else f"face {k - nv}"
            raise MeshError(f"{path}: OFF {what} is cut short ({' '.join(line)!r})")


#: the sizes (largest extent, in the file's units) a mesh may have: squares and cubes of its edge lengths, which
#: the tear's angle tests take, stay normal floats well inside this window
MIN_EXTENT, MAX_EXTENT = 1e-30, 1e30


def check_positions(path, pos: np.ndarray) -> None:
    """Positions a tissue can be made of: finite, and of a size inside [MIN_EXTENT, MAX_EXTENT]."""
    if not np.isfinite(pos).all():
        raise MeshError(f"{path}: vertex positions contain NaN or infinity")
    ext = float((pos.max(axis=0) - pos.min(axis=0)).max())
    if not ext > 0:
        raise MeshError(f"{path}: the mesh has zero size")
    far = float(np.abs(pos).max())
    if ext < MIN_EXTENT or far > MAX_EXTENT:
        raise MeshError(f"{path}: the mesh's size ({ext:.3g} across, {far:.3g} from the origin) is outside what "
                        f"the tear handles ({MIN_EXTENT:g} to {MAX_EXTENT:g} of the file's units): scale it")


def check_faces(path, faces: np.ndarray, nverts: int) -> None:
    """Faces are triangles of vertices the file has."""
    if faces.size and (faces.ndim != 2 or faces.shape[1] != 3):
        raise MeshError(f"{path}: faces must be triangles, got an array of shape {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= nverts):
        bad = int(faces.max() if faces.max() >= nverts else faces.min())
        raise MeshError(f"{path}: a face refers to vertex {bad}, but the mesh has {nverts} vertices")


def _loaded_mesh(path: Path, loaded) -> LoadedMesh:
    import trimesh

    scene = None
    parts = []
    if isinstance(loaded, trimesh.Scene):
        scene = loaded
        pieces = []
        for node in scene.graph.nodes_geometry:
            transform, gname = scene.graph[node]
            geom = scene.geometry.get(gname)
            if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
                continue
            pieces.append((node, gname, np.asarray(transform, np.float64), geom))
        if not pieces:
            raise MeshError(f"{path}: the scene holds no triangle mesh")
        parts = pieces
        meshes = pieces
    elif isinstance(loaded, trimesh.Trimesh):
        meshes = [(None, None, np.eye(4), loaded)]
    else:
        raise MeshError(f"{path}: holds no triangle mesh (got {type(loaded).__name__})")

    all_pos, all_faces, all_attrs = [], [], []
    offset = 0
    for i, (_, _, transform, tm) in enumerate(meshes):
        vertices = np.asarray(tm.vertices, np.float64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise MeshError(f"{path}: vertices must have 3 coordinates, got an array of shape {vertices.shape}")
        check_faces(path, np.asarray(tm.faces), len(vertices))
        pos = trimesh.transform_points(vertices, transform)
        attrs = _corner_attributes(tm)
        if "normal" in attrs:
            rot = transform[:3, :3]
            n = attrs["normal"] @ np.linalg.inv(rot)  # normals transform by the inverse transpose
            attrs["normal"] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
        if scene is not None:
            attrs[PART] = np.full(tm.faces.shape + (1,), float(i))
        all_pos.append(pos)
        all_faces.append(np.asarray(tm.faces, np.int64) + offset)
        all_attrs.append(attrs)
        offset += len(pos)
    pos = np.concatenate(all_pos)
    faces = np.concatenate(all_faces)
    if len(faces) == 0 or len(pos) == 0:
        raise MeshError(f"{path}: the mesh is empty")
    check_positions(path, pos)
    names = set(all_attrs[0])
    for a in all_attrs[1:]:
        names &= set(a)
    corner = {name: np.concatenate([a[name] for a in all_attrs]) for name in names}
    wpos, wfaces = weld(pos, faces)
    degenerate = (wfaces[:, 0] == wfaces[:, 1]) | (wfaces[:, 1] == wfaces[:, 2]) | (wfaces[:, 0] == wfaces[:, 2])
    if degenerate.all():
        raise MeshError(f"{path}: every face is degenerate")
    if degenerate.any():
        wfaces = wfaces[~degenerate]
        corner = {k: v[~degenerate] for k, v in corner.items()}
    return LoadedMesh(TissueMesh(wpos, wfaces, corner), path, scene, parts)


def _unweld(vertex_pos, face_vert, corner: dict):
    """Split welded vertices wherever their corners' attributes differ. Returns (pos, faces, attrs)."""
    names = sorted(corner)
    cols = [face_vert.reshape(-1, 1).astype(np.float64)]
    for n in names:
        cols.append(corner[n].reshape(len(face_vert) * 3, -1).astype(np.float64))
    key = np.concatenate(cols, axis=1)
    uniq, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    pos = vertex_pos[uniq[:, 0].astype(np.int64)]
    attrs = {}
    for n in names:
        flat = corner[n].reshape(len(face_vert) * 3, -1)
        attrs[n] = flat[first]
    return pos, inverse.reshape(-1, 3), attrs


def _to_trimesh(pos, faces, attrs, like: trimesh.Trimesh | None):
    import trimesh

    kwargs = {}
    if "normal" in attrs:
        kwargs["vertex_normals"] = attrs["normal"]
    visual = None
    if "uv" in attrs:
        material = getattr(getattr(like, "visual", None), "material", None) if like is not None else None
        visual = trimesh.visual.TextureVisuals(uv=attrs["uv"], material=material)
    elif "color" in attrs:
        visual = trimesh.visual.ColorVisuals(vertex_colors=np.clip(attrs["color"], 0, 255).astype(np.uint8))
    return trimesh.Trimesh(pos, faces, visual=visual, process=False, **kwargs)


def save_mesh(loaded: LoadedMesh, mesh: TissueMesh, out: str | Path) -> None:
    """Write ``mesh`` (torn from ``loaded``) to ``out`` in the format of its suffix, atomically: either the
    whole file appears or nothing does."""
    write_atomic(out, encode_mesh(loaded, mesh, out))


def encode_mesh(loaded: LoadedMesh, mesh: TissueMesh, out: str | Path) -> bytes:
    """The bytes of ``mesh`` (torn from ``loaded``) as a file in the format of ``out``'s suffix."""
    import trimesh

    out = Path(out)
    vpos, fvert, corner, _ = mesh.compact()
    if loaded.scene is None:
        pos, faces, attrs = _unweld(vpos, fvert, corner)
        data = _to_trimesh(pos, faces, attrs, None).export(file_type=out.suffix.lstrip(".").lower())
    else:
        scene = loaded.scene.copy()
        part = corner.pop(PART)[:, 0, 0].round().astype(np.int64)
        for i, (node, gname, transform, src) in enumerate(loaded.parts):
            sel = part == i
            if not sel.any():
                scene.delete_geometry(gname)
                continue
            pos, faces, attrs = _unweld(vpos, fvert[sel], {k: v[sel] for k, v in corner.items()})
            local = trimesh.transform_points(pos, np.linalg.inv(transform))
            if "normal" in attrs:
                n = attrs["normal"] @ transform[:3, :3]
                attrs["normal"] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
            scene.geometry[gname] = _to_trimesh(local, faces, attrs, src)
        data = scene.export(file_type=out.suffix.lstrip(".").lower())
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not isinstance(data, bytes):
        raise MeshError(f"{out}: {out.suffix} is not written as one file (use .obj, .ply, .stl, .off or .glb)")
    return data


def write_atomic(out: Path, data: bytes) -> None:
    """Write ``data`` to ``out``: either the whole file appears or nothing does."""
    write_all_atomic([(out, data)])


def write_all_atomic(files) -> None:
    """Write each (path, bytes) of ``files``, all or none: each goes to a temporary file beside its target, and
    only once all are written are they renamed into place. An OSError names the target, not the temporary."""
    written = []
    target = None
    try:
        for out, data in files:
            target = Path(out)
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=str(target.parent) or ".")
            written.append(tmp)
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.chmod(tmp, 0o644)  # an ordinary file, not mkstemp's private 0600
        for (out, _), tmp in zip(files, written):
            target = Path(out)
            os.replace(tmp, out)
    except OSError as exc:
        _remove(written)
        raise OSError(exc.errno, exc.strerror, str(target)) from None
    except BaseException:
        _remove(written)
        raise


def _remove(paths) -> None:
    for tmp in paths:
        if os.path.exists(tmp):
            os.unlink(tmp)


def save_mesh_arrays(mesh: TissueMesh, out: str | Path) -> None:
    """Write a mesh that was not loaded from a file (such as the default tissue)."""
    save_mesh(LoadedMesh(mesh, Path(out)), mesh, out)
