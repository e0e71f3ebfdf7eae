"""Skinned glTF and glb files: the mesh with its skin, the node hierarchy and the animation clips.

trimesh reads glTF geometry but drops skins and animations; pygltflib reads the structure, and this module
decodes the accessors it leaves as raw bytes: component types, ``normalized`` integers, interleaved buffer
views (``byteStride``), sparse accessors, and data in a glb's binary chunk, a data URI or a ``.bin`` file.

What a :class:`SkinnedModel` holds, all as numpy arrays:

- the skinned mesh in its own frame: ``positions`` (n, 3), ``faces`` (m, 3) of every triangle primitive of the
  first node that has both a mesh and a skin, and per vertex ``joints`` (n, 4; indices into the skin's joint
  list, JOINTS_0 read as uint8 or uint16) and ``weights`` (n, 4; WEIGHTS_0, float or normalised integers);
- the skin: ``joint_nodes`` (J,) and ``inverse_bind`` (J, 4, 4), from column-major MAT4 accessors;
- the nodes in an order where every parent comes before its children (``node_parent`` (N,), -1 for a root,
  and each node's rest ``node_trs`` (N, 10): translation, rotation x y z w, scale; or ``node_matrix`` for a
  node given by a matrix);
- ``clips``: every animation as channels (node, path, interpolation, key times, key values).

Skinning follows the glTF rule: a skinned vertex is ``sum_k w_k (world(joint_k) @ inverse_bind_k) @ v``; the
mesh node's own transform does not apply. So the skinned positions are in the scene's world frame.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..mesh.io import MeshError

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
PATHS = ("translation", "rotation", "scale")
INTERPOLATIONS = ("LINEAR", "STEP", "CUBICSPLINE")


@dataclass
class Channel:
    node: int  # index into the model's node order
    path: str  # "translation", "rotation" or "scale"
    interpolation: str  # "LINEAR", "STEP" or "CUBICSPLINE"
    times: np.ndarray  # (k,) seconds, increasing
    values: np.ndarray  # (k, c), or (k, 3, c) for CUBICSPLINE: in-tangent, value, out-tangent


@dataclass
class Clip:
    name: str
    channels: list[Channel]

    @property
    def duration(self) -> float:
        return max((float(c.times[-1]) for c in self.channels), default=0.0)


@dataclass
class SkinnedModel:
    path: Path
    positions: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    joint_nodes: np.ndarray
    inverse_bind: np.ndarray
    node_names: list[str]
    node_parent: np.ndarray
    node_trs: np.ndarray
    node_matrix: dict[int, np.ndarray] = field(default_factory=dict)
    clips: list[Clip] = field(default_factory=list)
    mesh_node: int = -1  # the skinned mesh's node (its transform places the rest mesh in the scene)
    face_part: np.ndarray | None = None  # (m,) the index of the primitive each face came from
    document: object = None  # the parsed file (pygltflib GLTF2), for writing it back
    corner: dict[str, np.ndarray] = field(default_factory=dict)  # per face corner: uv (m, 3, 2), normal (m, 3, 3)


def _buffer_bytes(gltf, index: int, base: Path, path: Path) -> bytes:
    buf = gltf.buffers[index]
    if buf.uri is None:
        blob = gltf.binary_blob()
        if blob is None:
            raise MeshError(f"{path}: buffer {index} has no data")
        return blob
    if buf.uri.startswith("data:"):
        try:
            return base64.b64decode(buf.uri.split(",", 1)[1])
        except (ValueError, IndexError):
            raise MeshError(f"{path}: buffer {index} has a malformed data URI") from None
    try:
        return (base / buf.uri).read_bytes()
    except OSError as exc:
        raise MeshError(f"{path}: buffer {index} file {buf.uri!r} cannot be read ({exc.strerror})") from None


class _Accessors:
    def __init__(self, gltf, path: Path):
        self.gltf, self.path, self.base = gltf, path, path.parent
        self._buffers: dict[int, bytes] = {}

    def _view(self, index: int) -> tuple[bytes, int, int | None]:
        views = self.gltf.bufferViews
        if index is None or not 0 <= index < len(views):
            raise MeshError(f"{self.path}: buffer view {index} does not exist")
        view = views[index]
        if view.buffer not in self._buffers:
            self._buffers[view.buffer] = _buffer_bytes(self.gltf, view.buffer, self.base, self.path)
        data = self._buffers[view.buffer]
        start = view.byteOffset or 0
        end = start + view.byteLength
        if end > len(data):
            raise MeshError(f"{self.path}: buffer view {index} runs past the end of its buffer")
        return data[start:end], view.byteLength, view.byteStride

    def read(self, index: int, what: str) -> np.ndarray:
        """Accessor ``index`` as an array (count, width) of its component type; floats for normalised ones."""
        accs = self.gltf.accessors
        if index is None or not 0 <= index < len(accs):
            raise MeshError(f"{self.path}: {what} refers to accessor {index}, which does not exist")
        acc = accs[index]
        dtype = _COMPONENT.get(acc.componentType)
        width = _WIDTH.get(acc.type)
        if dtype is None or width is None:
            raise MeshError(f"{self.path}: accessor {index} ({what}) has an unknown component or element type")
        item = np.dtype(dtype).itemsize
        if acc.type in ("MAT2", "MAT3") and item < 4:
            raise MeshError(f"{self.path}: accessor {index} ({what}) is a padded small matrix, not supported")
        count = acc.count
        if acc.bufferView is None:
            out = np.zeros((count, width), dtype)
        else:
            data, length, stride = self._view(acc.bufferView)
            offset = acc.byteOffset or 0
            elem = item * width
            stride = stride or elem
            if count and offset + stride * (count - 1) + elem > length:
                raise MeshError(f"{self.path}: accessor {index} ({what}) runs past the end of its buffer view")
            raw = np.frombuffer(data, np.uint8, count=stride * (count - 1) + elem if count else 0, offset=offset)
            rows = np.lib.stride_tricks.as_strided(raw, shape=(count, elem), strides=(stride, 1)) if count else \
                np.zeros((0, elem), np.uint8)
            out = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder("<")).reshape(count, width)
            out = out.astype(dtype)
        if acc.sparse is not None:
            out = out.copy()
            sp = acc.sparse
            idata, ilength, _ = self._view(sp.indices.bufferView)
            itype = _COMPONENT.get(sp.indices.componentType)
            ids = np.frombuffer(idata, itype, count=sp.count, offset=sp.indices.byteOffset or 0).astype(np.int64)
            vdata, _, _ = self._view(sp.values.bufferView)
            vals = np.frombuffer(vdata, dtype, count=sp.count * width, offset=sp.values.byteOffset or 0)
            if len(ids) and (ids.min() < 0 or ids.max() >= count):
                raise MeshError(f"{self.path}: accessor {index} ({what}) has sparse indices out of range")
            out[ids] = vals.reshape(-1, width)
        if acc.normalized and dtype is not np.float32:
            out = _normalised(out, dtype)
        return out


def _normalised(values: np.ndarray, dtype) -> np.ndarray:
    info = np.iinfo(dtype)
    f = values.astype(np.float64) / info.max
    return np.maximum(f, -1.0) if info.min < 0 else f


def _local_matrix(path, index: int, node) -> tuple[np.ndarray | None, np.ndarray]:
    """(matrix, trs): a node's 4x4 matrix (column-major in the file) if it has one, and its TRS otherwise.
    MeshError for a transform that is malformed, not finite, or rotates by a zero quaternion."""
    t, r, sc = node.translation or (0.0, 0.0, 0.0), node.rotation or (0.0, 0.0, 0.0, 1.0), node.scale or (1.0, 1.0, 1.0)
    try:
        trs = np.array([*t, *r, *sc], np.float64)
    except (TypeError, ValueError):
        trs = np.zeros(0)
    if (len(t), len(r), len(sc)) != (3, 4, 3) or not np.isfinite(trs).all():
        raise MeshError(f"{path}: node {index} has a malformed or non-finite translation, rotation or scale")
    if not np.abs(trs[3:7]).max() > 0:
        raise MeshError(f"{path}: node {index} rotates by a zero quaternion")
    if node.matrix is not None:
        m = np.asarray(node.matrix, np.float64)
        if m.shape != (16,) or not np.isfinite(m).all():
            raise MeshError(f"{path}: node {index} has a matrix that is not 16 finite numbers")
        m = m.reshape(4, 4).T
        if not np.allclose(m, np.eye(4)):
            return m, trs
    return None, trs


def read_document(path: str | Path):
    """The parsed glTF document of a glTF/glb file (pygltflib's GLTF2); MeshError naming the file otherwise."""
    import pygltflib

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such file")
    try:
        gltf = pygltflib.GLTF2().load(str(path))
    except Exception as exc:  # pygltflib raises many kinds for a broken file
        raise MeshError(f"{path}: not a readable glTF file ({type(exc).__name__})") from None
    if gltf is None:
        raise MeshError(f"{path}: not a readable glTF file")
    return gltf


def has_skin(gltf) -> bool:
    """Whether a parsed document has a node with both a mesh and a skin."""
    return any(n.mesh is not None and n.skin is not None for n in gltf.nodes or [])


def load_gltf(path: str | Path, gltf=None) -> SkinnedModel:
    """Read a skinned glTF/glb file (``gltf``: its document, when already parsed). MeshError (one line naming
    the file and what is wrong) for anything else."""
    path = Path(path)
    if gltf is None:
        gltf = read_document(path)
    acc = _Accessors(gltf, path)
    nodes = gltf.nodes or []
    skinned = [i for i, n in enumerate(nodes) if n.mesh is not None and n.skin is not None]
    if not skinned:
        raise MeshError(f"{path}: no node has both a mesh and a skin")
    mesh_node = skinned[0]
    # nodes in an order where parents come first
    parent = np.full(len(nodes), -1, np.int64)
    for i, n in enumerate(nodes):
        for c in n.children or []:
            if not 0 <= c < len(nodes) or parent[c] >= 0:
                raise MeshError(f"{path}: node {i} has a bad or shared child {c}")
            parent[c] = i
    order: list[int] = []
    stack = [i for i in range(len(nodes)) if parent[i] < 0][::-1]
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend((nodes[i].children or [])[::-1])
    if len(order) != len(nodes):
        raise MeshError(f"{path}: the node hierarchy has a cycle")
    rank = np.empty(len(nodes), np.int64)
    rank[order] = np.arange(len(order))
    node_parent = np.array([rank[parent[i]] if parent[i] >= 0 else -1 for i in order], np.int64)
    node_trs = np.zeros((len(order), 10))
    node_matrix = {}
    for k, i in enumerate(order):
        m, trs = _local_matrix(path, i, nodes[i])
        node_trs[k] = trs
        if m is not None:
            node_matrix[k] = m
    # the skin
    skin = gltf.skins[nodes[mesh_node].skin]
    joint_nodes = np.array([rank[j] for j in skin.joints], np.int64)
    if skin.inverseBindMatrices is not None:
        ibm = acc.read(skin.inverseBindMatrices, "inverseBindMatrices").astype(np.float64)
        if ibm.shape != (len(joint_nodes), 16):
            raise MeshError(f"{path}: the skin has {len(joint_nodes)} joints but {len(ibm)} inverse bind matrices")
        inverse_bind = ibm.reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major in the file
        lin = inverse_bind[:, :3, :3]
        size = np.abs(lin).max(axis=(1, 2)) if np.isfinite(ibm).all() else np.zeros(len(ibm))
        flat = (size == 0) | (np.abs(np.linalg.det(lin / np.maximum(size, 1e-300)[:, None, None])) < 1e-9)
        if flat.any():  # a joint could not take its vertices anywhere (and skinning would fill them with NaN)
            raise MeshError(f"{path}: the inverse bind matrix of joint {int(np.argmax(flat))} is singular or not "
                            "finite")
    else:
        inverse_bind = np.repeat(np.eye(4)[None], len(joint_nodes), axis=0)
    # the mesh: every triangle primitive
    pos_parts, face_parts, joint_parts, weight_parts, uv_parts, normal_parts = [], [], [], [], [], []
    part_parts = []
    base = 0
    for pi, prim in enumerate(gltf.meshes[nodes[mesh_node].mesh].primitives):
        if prim.mode not in (None, 4):
            continue
        a = prim.attributes
        if a.POSITION is None or a.JOINTS_0 is None or a.WEIGHTS_0 is None:
            raise MeshError(f"{path}: a skinned primitive lacks POSITION, JOINTS_0 or WEIGHTS_0")
        p = acc.read(a.POSITION, "POSITION").astype(np.float64)
        j = acc.read(a.JOINTS_0, "JOINTS_0")
        if j.dtype not in (np.uint8, np.uint16):
            raise MeshError(f"{path}: JOINTS_0 must be unsigned bytes or shorts, got {j.dtype}")
        w = acc.read(a.WEIGHTS_0, "WEIGHTS_0").astype(np.float64)
        if len(j) != len(p) or len(w) != len(p):
            raise MeshError(f"{path}: JOINTS_0 and WEIGHTS_0 do not have one row per vertex")
        idx = acc.read(prim.indices, "indices").ravel().astype(np.int64) if prim.indices is not None \
            else np.arange(len(p))
        if len(idx) % 3 or (len(idx) and (idx.min() < 0 or idx.max() >= len(p))):
            raise MeshError(f"{path}: triangle indices are not whole triangles of existing vertices")
        f = idx.reshape(-1, 3)
        if j.size and j.max() >= len(joint_nodes):
            raise MeshError(f"{path}: JOINTS_0 names a joint the skin does not have")
        pos_parts.append(p)
        face_parts.append(f + base)
        part_parts.append(np.full(len(f), pi, np.int64))
        joint_parts.append(j.astype(np.int32))
        weight_parts.append(w)
        if a.TEXCOORD_0 is not None:
            uv_parts.append(acc.read(a.TEXCOORD_0, "TEXCOORD_0").astype(np.float64)[f])
        if a.NORMAL is not None:
            normal_parts.append(acc.read(a.NORMAL, "NORMAL").astype(np.float64)[f])
        base += len(p)
    if not pos_parts:
        raise MeshError(f"{path}: the skinned mesh has no triangles")
    weights = np.concatenate(weight_parts)
    total = weights.sum(axis=1, keepdims=True)
    if not np.isfinite(weights).all() or (weights < 0).any() or (total <= 0).any():
        raise MeshError(f"{path}: WEIGHTS_0 holds negative, non-finite or all-zero weights")
    corner = {}
    if len(uv_parts) == len(pos_parts):
        corner["uv"] = np.concatenate(uv_parts)
    if len(normal_parts) == len(pos_parts):
        corner["normal"] = np.concatenate(normal_parts)
    model = SkinnedModel(path, np.concatenate(pos_parts), np.concatenate(face_parts), np.concatenate(joint_parts),
                         weights / total, joint_nodes, inverse_bind, [nodes[i].name or f"node{i}" for i in order],
                         node_parent, node_trs, node_matrix, mesh_node=int(rank[mesh_node]),
                         face_part=np.concatenate(part_parts), corner=corner, document=gltf)
    # the clips
    for ai, anim in enumerate(gltf.animations or []):
        channels = []
        for ch in anim.channels:
            if ch.target is None or ch.target.node is None or ch.target.path not in PATHS:
                continue  # morph-target weights and the like: not animated here
            sampler = anim.samplers[ch.sampler]
            interp = sampler.interpolation or "LINEAR"
            if interp not in INTERPOLATIONS:
                raise MeshError(f"{path}: animation {ai} uses unknown interpolation {interp!r}")
            times = acc.read(sampler.input, "animation input").astype(np.float64).ravel()
            values = acc.read(sampler.output, "animation output").astype(np.float64)
            width = 4 if ch.target.path == "rotation" else 3
            values = values.reshape(len(times), 3, width) if interp == "CUBICSPLINE" else values.reshape(-1, width)
            if len(values) != len(times) or not len(times) or (np.diff(times) < 0).any():
                raise MeshError(f"{path}: animation {ai} has key times and values that do not match")
            if not (np.isfinite(times).all() and np.isfinite(values).all()):
                raise MeshError(f"{path}: animation {ai} has key times or values that are not finite")
            if ch.target.path == "rotation" and not (np.abs(values[:, 1] if values.ndim == 3 else values).max(
                    axis=-1) > 0).all():
                raise MeshError(f"{path}: animation {ai} rotates by a zero quaternion")
            channels.append(Channel(int(rank[ch.target.node]), ch.target.path, interp, times, values))
        model.clips.append(Clip(anim.name or f"clip{ai}", channels))
    return model
