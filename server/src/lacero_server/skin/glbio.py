"""Skinned glb files in and out of the tear engine, keeping everything the file had.

On load the skinned mesh is placed in the scene's world frame at its rest pose (its node's world transform,
which is what skinning the rest pose gives), welded by position for topology, and its per-vertex data becomes
per-corner attributes of the :class:`TissueMesh`: UVs, normals, skin joints and weights (so a tear
interpolates them, keeping each new corner's 4 strongest influences) and the primitive each face came from.

On save the torn mesh is split again wherever corners differ (the input's seams come back, and the tear's
are added), taken back into the mesh node's frame, and written as new accessors appended to the file's
binary buffer; the skinned primitives are pointed at them (one per input primitive, with its material) and
everything else (nodes, joints, inverse bind matrices, clips, materials, textures, images, other meshes) is
written back untouched. JOINTS_0 is written as unsigned shorts, WEIGHTS_0 as float32.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..mesh.io import PART, MeshError, _unweld, check_positions, weld, write_atomic
from ..mesh.tissue import SKIN_JOINTS, SKIN_WEIGHTS, TissueMesh
from .gltf import SkinnedModel, has_skin, load_gltf, read_document
from .pose import Skeleton

_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass
class LoadedSkinned:
    mesh: TissueMesh
    model: SkinnedModel
    path: Path
    placement: np.ndarray  # 4x4: the mesh node's world transform at rest (mesh frame -> world frame)

    def session_parts(self):
        """What a session is made of: a maker of the tissue mesh (every corner attribute but the primitive
        bookkeeping) and the skin (model, placement)."""
        keep = [k for k in self.mesh.corner_attr if k != PART]
        return self.mesh.maker(keep), (self.model, self.placement)


def skinned_document(path: str | Path):
    """The parsed document of a glTF/glb file with a skinned mesh, or None (not glTF, unreadable, or without a
    skin: the caller's ordinary mesh reader then says what it makes of the file)."""
    if Path(path).suffix.lower() not in (".glb", ".gltf"):
        return None
    try:
        doc = read_document(path)
    except MeshError:
        return None
    return doc if has_skin(doc) else None


def load_skinned(path: str | Path, document=None) -> LoadedSkinned:
    """A skinned file as a TissueMesh in the world frame (``document``: the file already parsed)."""
    try:
        return _load_skinned(path, document)
    except MeshError:
        raise
    except Exception as exc:  # numpy and pygltflib on malformed data (a joint that is no node, a VEC2 position)
        raise MeshError(f"{path}: cannot use skinned model ({type(exc).__name__}: {exc})") from None


def _load_skinned(path, document) -> LoadedSkinned:
    model = load_gltf(path, document)
    sk = Skeleton(model)
    sk.pose(None, 0.0)
    w = sk.world(model.mesh_node).copy()
    pos = model.positions @ w[:3, :3].T + w[:3, 3]
    faces = model.faces
    corner = {PART: model.face_part.astype(np.float64)[:, None, None].repeat(3, axis=1),
              SKIN_JOINTS: model.joints[faces].astype(np.int64), SKIN_WEIGHTS: model.weights[faces]}
    if "uv" in model.corner:
        corner["uv"] = model.corner["uv"]
    if "normal" in model.corner:
        n = model.corner["normal"] @ np.linalg.inv(w[:3, :3])
        corner["normal"] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
    check_positions(path, pos)  # (the reader already checked that the faces index existing vertices)
    wpos, wfaces = weld(pos, faces)
    bad = (wfaces[:, 0] == wfaces[:, 1]) | (wfaces[:, 1] == wfaces[:, 2]) | (wfaces[:, 0] == wfaces[:, 2])
    if bad.all():
        raise MeshError(f"{path}: every face of the skinned mesh is degenerate")
    corner = {k: v[~bad] for k, v in corner.items()}
    return LoadedSkinned(TissueMesh(wpos, wfaces[~bad], corner), model, Path(path), w)


def _blob_and_views(gltf, path: Path):
    """All of the file's buffers as one byte string, and its buffer views moved onto it."""
    from .gltf import _buffer_bytes

    blob = bytearray()
    for i in range(len(gltf.buffers)):
        data = _buffer_bytes(gltf, i, path.parent, path)
        base = len(blob)
        blob += data
        blob += b"\0" * (-len(blob) % 4)
        for v in gltf.bufferViews:
            if v.buffer == i:
                v.buffer = -1 - base  # marked: resolved below, once every buffer is placed
    for v in gltf.bufferViews:
        v.byteOffset = (v.byteOffset or 0) + (-1 - v.buffer)
        v.buffer = 0
    return blob


def save_skinned(loaded: LoadedSkinned, mesh: TissueMesh, out: str | Path) -> None:
    """Write the torn skinned mesh as a glb with everything else the input had (see the module docstring),
    atomically: either the whole file appears or nothing does."""
    write_atomic(out, encode_skinned(loaded, mesh, out))


def encode_skinned(loaded: LoadedSkinned, mesh: TissueMesh, out: str | Path) -> bytes:
    """The bytes of the torn skinned mesh as a glb (``out``: where it goes, for the messages)."""
    import pygltflib

    out = Path(out)
    if out.suffix.lower() != ".glb":
        raise MeshError(f"{out}: a skinned model is written as .glb")
    gltf = copy.deepcopy(loaded.model.document)
    blob = _blob_and_views(gltf, loaded.path)
    vpos, fvert, corner, _ = mesh.compact()
    part = corner.pop(PART)[:, 0, 0].round().astype(np.int64)
    inv = np.linalg.inv(loaded.placement)
    node = gltf.nodes[next(i for i, n in enumerate(gltf.nodes) if n.mesh is not None and n.skin is not None)]
    src = gltf.meshes[node.mesh]
    prims = []

    def add(array: np.ndarray, ctype: int, atype: str, target: int, minmax: bool = False) -> int:
        nonlocal blob
        data = np.ascontiguousarray(array).tobytes()
        blob += b"\0" * (-len(blob) % 4)
        gltf.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data),
                                                     target=target))
        blob += data
        acc = pygltflib.Accessor(bufferView=len(gltf.bufferViews) - 1, componentType=ctype, count=len(array),
                                 type=atype)
        if minmax:
            acc.min = [float(x) for x in array.min(axis=0)]
            acc.max = [float(x) for x in array.max(axis=0)]
        gltf.accessors.append(acc)
        return len(gltf.accessors) - 1

    for pi, prim in enumerate(src.primitives):
        if prim.mode not in (None, 4):
            prims.append(prim)
            continue
        sel = part == pi
        if not sel.any():
            continue  # the tear cut this primitive away entirely
        pos, faces, attrs = _unweld(vpos, fvert[sel], {k: v[sel] for k, v in corner.items()})
        local = pos @ inv[:3, :3].T + inv[:3, 3]
        joints = attrs[SKIN_JOINTS].round().astype(np.uint16)
        weights = attrs[SKIN_WEIGHTS].astype(np.float32)
        weights /= weights.sum(axis=1, keepdims=True)
        new = copy.deepcopy(prim)
        a = new.attributes
        a.POSITION = add(local.astype(np.float32), 5126, "VEC3", _ARRAY_BUFFER, minmax=True)
        a.JOINTS_0 = add(joints, 5123, "VEC4", _ARRAY_BUFFER)
        a.WEIGHTS_0 = add(weights, 5126, "VEC4", _ARRAY_BUFFER)
        if "normal" in attrs:
            n = attrs["normal"] @ loaded.placement[:3, :3]
            n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
            a.NORMAL = add(n.astype(np.float32), 5126, "VEC3", _ARRAY_BUFFER)
        else:
            a.NORMAL = None
        a.TEXCOORD_0 = add(attrs["uv"].astype(np.float32), 5126, "VEC2", _ARRAY_BUFFER) if "uv" in attrs else None
        a.TANGENT = None  # tangents are not carried through a tear; a viewer recomputes them
        new.indices = add(faces.astype(np.uint32).ravel(), 5125, "SCALAR", _ELEMENT_ARRAY_BUFFER)
        new.targets = None  # morph targets do not survive the change of vertices
        prims.append(new)
    if not prims:
        raise MeshError(f"{out}: the tear removed the whole skinned mesh")
    src.primitives = prims
    gltf.buffers = [pygltflib.Buffer(byteLength=len(blob))]
    gltf.set_binary_blob(bytes(blob))
    return b"".join(gltf.save_to_bytes())
