"""Skinned models: the glTF skin reader, clip sampling and linear blend skinning against their references.

The two skinned test files live in ../shared/models/rigged/ (skipped with a reason when absent); accessor
decoding is also checked on small glTF files built here, in memory.
"""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import trimesh

from lacero_server.mesh.io import MeshError
from lacero_server.skin.gltf import Channel, Clip, _Accessors, load_gltf
from lacero_server.skin.pose import Skeleton, pack_clip, pose_kernel, skin_kernel
from lacero_server.skin.reference import joint_matrices_reference, sample_channel, skin_reference
from meshcheck import shared_model

RIGGED = {"CesiumMan.glb": dict(vertices=3273, faces=4672, joints=19, channels=57, joint_dtype="uint16"),
          "RiggedSimple.glb": dict(vertices=960, faces=892, joints=4, channels=12, joint_dtype="uint8")}


@pytest.fixture(scope="module", params=sorted(RIGGED))
def rigged(request):
    return request.param, load_gltf(shared_model(f"rigged/{request.param}"))


def test_the_skin_is_read_whole(rigged):
    name, m = rigged
    want = RIGGED[name]
    assert len(m.positions) == want["vertices"] and len(m.faces) == want["faces"]
    assert len(m.joint_nodes) == len(m.inverse_bind) == want["joints"]
    assert len(m.clips) == 1 and len(m.clips[0].channels) == want["channels"] and m.clips[0].duration > 0
    assert m.joints.shape == m.weights.shape == (len(m.positions), 4)
    assert m.joints.min() >= 0 and m.joints.max() < want["joints"]
    np.testing.assert_allclose(m.weights.sum(axis=1), 1.0, atol=1e-12)
    assert (m.weights >= 0).all()
    # the file's own JOINTS_0 type is the one the reader decoded
    g = pygltflib.GLTF2().load(str(shared_model(f"rigged/{name}")))
    prim = g.meshes[0].primitives[0]
    assert {5121: "uint8", 5123: "uint16"}[g.accessors[prim.attributes.JOINTS_0].componentType] == want["joint_dtype"]
    # parents come before their children
    assert all(p < i for i, p in enumerate(m.node_parent) if p >= 0)
    assert set(m.corner) == {"uv", "normal"} and m.corner["uv"].shape == (len(m.faces), 3, 2)


def test_skinning_the_rest_pose_gives_the_stored_mesh_in_its_place(rigged):
    _, m = rigged
    sk = Skeleton(m)
    mats = sk.pose(None, 0.0)
    out = np.empty_like(m.positions)
    skin_kernel(m.positions, m.joints, m.weights, mats, out)
    w = sk.world(m.mesh_node)
    placed = m.positions @ w[:3, :3].T + w[:3, 3]
    size = np.ptp(placed, axis=0).max()
    assert np.abs(out - placed).max() <= 1e-6 * size


@pytest.mark.parametrize("seed", [0, 1])
def test_joint_matrices_match_the_reference_at_any_time(rigged, seed):
    _, m = rigged
    sk = Skeleton(m)
    rng = np.random.default_rng(seed)
    duration = m.clips[0].duration
    keys = np.unique(np.concatenate([c.times for c in m.clips[0].channels]))
    times = np.concatenate([rng.uniform(-0.5, duration + 0.5, 20), keys[:5], [0.0, duration]])
    for t in times:
        got = sk.pose(0, t)
        want = joint_matrices_reference(m, 0, t)
        assert np.abs(got - want).max() <= 1e-9, t
    np.testing.assert_allclose(sk.pose(None, 0.0), joint_matrices_reference(m, None, 0.0), atol=1e-12)


def test_skinning_matches_the_reference_and_moves_the_model(rigged):
    _, m = rigged
    sk = Skeleton(m)
    out = np.empty_like(m.positions)
    rest = np.empty_like(m.positions)
    skin_kernel(m.positions, m.joints, m.weights, sk.pose(None, 0.0), rest)
    moved = 0.0
    for t in np.linspace(0.0, m.clips[0].duration, 7):
        mats = sk.pose(0, t)
        skin_kernel(m.positions, m.joints, m.weights, mats, out)
        want = skin_reference(m.positions, m.joints, m.weights, mats)
        size = np.ptp(want, axis=0).max()
        assert np.abs(out - want).max() <= 1e-12 * size
        moved = max(moved, np.abs(out - rest).max() / size)
    assert moved > 0.02  # the clip really animates the mesh


# -- interpolation, on clips made here ------------------------------------------------------------------------


def _pose_of(channel: Channel, t: float) -> np.ndarray:
    """The sampled TRS of node 0 through the kernel."""
    pc = pack_clip(Clip("c", [channel]))
    trs = np.zeros((1, 10))
    rest = np.array([[0, 0, 0, 0, 0, 0, 1, 1, 1, 1]], float)
    pose_kernel(t, rest, pc.node, pc.path, pc.interp, pc.start, pc.times, pc.values, np.array([-1]),
                np.zeros(1, bool), np.eye(4)[None], np.zeros(0, np.int64), np.zeros((0, 4, 4)), trs,
                np.zeros((1, 4, 4)), np.zeros((0, 4, 4)))
    return trs[0]


def test_step_linear_and_cubic_translation():
    times = np.array([0.0, 1.0, 3.0])
    vals = np.array([[0.0, 0, 0], [1.0, 2, 0], [3.0, 2, 4]])
    step = Channel(0, "translation", "STEP", times, vals)
    lin = Channel(0, "translation", "LINEAR", times, vals)
    tangents = np.zeros((3, 3, 3))
    tangents[:, 1] = vals
    cub = Channel(0, "translation", "CUBICSPLINE", times, tangents)
    for t in (-1.0, 0.0, 0.25, 1.0, 2.0, 2.999, 3.0, 9.0):
        for ch in (step, lin, cub):
            np.testing.assert_allclose(_pose_of(ch, t)[:3], sample_channel(ch, t), atol=1e-12)
    np.testing.assert_allclose(_pose_of(step, 0.9)[:3], [0, 0, 0])
    np.testing.assert_allclose(_pose_of(lin, 2.0)[:3], [2, 2, 2])
    np.testing.assert_allclose(_pose_of(cub, 0.5)[:3], [0.5, 1, 0])  # zero tangents: smoothstep midpoint
    # tangents scale with the key interval: a straight line through the keys at unit speed
    line = Channel(0, "translation", "CUBICSPLINE", np.array([0.0, 2.0]),
                   np.array([[[1.0, 0, 0], [0, 0, 0], [1, 0, 0]], [[1, 0, 0], [2, 0, 0], [1, 0, 0]]]))
    np.testing.assert_allclose(_pose_of(line, 0.5)[:3], [0.5, 0, 0], atol=1e-12)


def test_rotation_slerps_the_short_way_and_stays_unit():
    a = np.array([0.0, 0, 0, 1])
    b = -np.array([0.0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 degrees about z, the long-way sign
    ch = Channel(0, "rotation", "LINEAR", np.array([0.0, 1.0]), np.stack([a, b]))
    q = _pose_of(ch, 0.5)[3:7]
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(np.abs(q), [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)], atol=1e-12)
    np.testing.assert_allclose(q, sample_channel(ch, 0.5), atol=1e-12)


# -- accessor decoding on files made here ---------------------------------------------------------------------


def _gltf_with(blob: bytes, views, accessors) -> pygltflib.GLTF2:
    uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    return pygltflib.GLTF2(buffers=[pygltflib.Buffer(uri=uri, byteLength=len(blob))],
                           bufferViews=[pygltflib.BufferView(**v) for v in views],
                           accessors=[pygltflib.Accessor(**a) for a in accessors])


def test_interleaved_normalised_and_sparse_accessors():
    # two vertices interleaved: a float32 VEC3 then normalised uint8 VEC4 weights and uint16 VEC4 joints
    rows = []
    for p, w, j in (((1.0, 2.0, 3.0), (255, 0, 0, 0), (1, 2, 3, 4)), ((4.0, 5.0, 6.0), (128, 127, 0, 0), (9, 8, 7, 6))):
        rows.append(np.array(p, "<f4").tobytes() + bytes(w) + np.array(j, "<u2").tobytes())
    stride = len(rows[0])
    # sparse: replace element 1 of a 3-float accessor with 7
    sparse_idx = np.array([1], "<u2").tobytes() + b"\0\0"
    sparse_val = np.array([7.0], "<f4").tobytes()
    base = np.array([0.5, 0.5, 0.5], "<f4").tobytes()
    blob = b"".join(rows) + base + sparse_idx + sparse_val
    n = len(b"".join(rows))
    g = _gltf_with(blob, [dict(buffer=0, byteOffset=0, byteLength=n, byteStride=stride),
                          dict(buffer=0, byteOffset=n, byteLength=12), dict(buffer=0, byteOffset=n + 12, byteLength=4),
                          dict(buffer=0, byteOffset=n + 16, byteLength=4)],
                   [dict(bufferView=0, byteOffset=0, componentType=5126, count=2, type="VEC3"),
                    dict(bufferView=0, byteOffset=12, componentType=5121, count=2, type="VEC4", normalized=True),
                    dict(bufferView=0, byteOffset=16, componentType=5123, count=2, type="VEC4"),
                    dict(bufferView=1, componentType=5126, count=3, type="SCALAR",
                         sparse=pygltflib.Sparse(count=1,
                                                 indices=pygltflib.AccessorSparseIndices(bufferView=2,
                                                                                         componentType=5123),
                                                 values=pygltflib.AccessorSparseValues(bufferView=3)))])
    acc = _Accessors(g, Path("made.gltf"))
    np.testing.assert_array_equal(acc.read(0, "POSITION"), [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(acc.read(1, "WEIGHTS_0"), [[1, 0, 0, 0], [128 / 255, 127 / 255, 0, 0]])
    assert acc.read(2, "JOINTS_0").dtype == np.uint16
    np.testing.assert_array_equal(acc.read(2, "JOINTS_0"), [[1, 2, 3, 4], [9, 8, 7, 6]])
    np.testing.assert_array_equal(acc.read(3, "x").ravel(), [0.5, 7.0, 0.5])
    with pytest.raises(MeshError, match="accessor 9"):
        acc.read(9, "NORMAL")
    short = _gltf_with(blob[:20], [dict(buffer=0, byteOffset=0, byteLength=20)],
                       [dict(bufferView=0, componentType=5126, count=3, type="VEC3")])
    with pytest.raises(MeshError, match="runs past"):
        _Accessors(short, Path("short.gltf")).read(0, "POSITION")


def test_files_that_are_not_skinned_models(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        load_gltf(tmp_path / "none.glb")
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"not a gltf at all")
    with pytest.raises(MeshError, match="junk.glb"):
        load_gltf(junk)
    plain = tmp_path / "box.glb"
    trimesh.creation.box().export(str(plain))
    with pytest.raises(MeshError, match="no node has both a mesh and a skin"):
        load_gltf(plain)


# -- the offline tear of a skinned glb ----------------------------------------------------------------------------


def _cut(tmp_path: Path, y: float, x0: float, x1: float, z: float, blade: float) -> Path:
    """A horizontal cut at height y in the world frame (y up), the blade standing along +z."""
    import json
    import math

    q = [math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)]
    lines = [json.dumps({"format": "lacero-gesture", "version": 1, "tool": {"kind": "scalpel", "blade_length": blade}}),
             json.dumps({"t": 0.0, "p": [x0, y, z], "q": q, "active": False})]
    for i in range(61):
        lines.append(json.dumps({"t": (i + 1) / 90, "p": [x0 + (x1 - x0) * i / 60, y, z], "q": q, "active": True}))
    path = tmp_path / "cut.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


CUTS = {"CesiumMan.glb": dict(y=1.1, x0=-0.3, x1=0.25, z=-0.3, blade=0.6),
        "RiggedSimple.glb": dict(y=4.0, x0=-1.5, x1=1.5, z=-1.5, blade=3.0)}


@pytest.mark.parametrize("name", sorted(CUTS))
def test_a_torn_skinned_glb_keeps_everything_and_still_animates(tmp_path, name):
    from lacero_server.cli import main

    src = shared_model(f"rigged/{name}")
    out = tmp_path / "torn.glb"
    assert main(["tear", str(src), str(_cut(tmp_path, **CUTS[name])), "--out", str(out)]) == 0
    a, b = load_gltf(src), load_gltf(out)
    assert len(b.faces) > len(a.faces) and len(b.positions) > len(a.positions)  # it tore
    # the skin, the hierarchy and the clips are the input's
    np.testing.assert_array_equal(a.joint_nodes, b.joint_nodes)
    np.testing.assert_array_equal(a.inverse_bind, b.inverse_bind)
    assert a.node_names == b.node_names and np.array_equal(a.node_parent, b.node_parent)
    for ca, cb in zip(a.clips[0].channels, b.clips[0].channels, strict=True):
        assert (ca.node, ca.path, ca.interpolation) == (cb.node, cb.path, cb.interpolation)
        np.testing.assert_array_equal(ca.values, cb.values)
    ga, gb = (pygltflib.GLTF2().load(str(p)) for p in (src, out))
    for what in ("materials", "textures", "images", "samplers", "skins", "animations"):
        assert len(getattr(ga, what) or []) == len(getattr(gb, what) or []), what
    assert gb.accessors[gb.meshes[0].primitives[0].attributes.WEIGHTS_0].componentType == 5126  # float32
    # weights: at most 4 influences, summing to 1
    np.testing.assert_allclose(b.weights.sum(axis=1), 1.0, atol=1e-6)
    assert ((b.weights > 0).sum(axis=1) <= 4).all() and (b.weights >= 0).all()
    # no more positions with more than one set of influences than the input had (none, for these models): the
    # copies of a vertex the file holds move together, so the torn model animates without cracks
    def split_influences(m):
        dense = np.zeros((len(m.positions), int(m.joints.max()) + 1))
        np.add.at(dense, (np.repeat(np.arange(len(m.positions)), 4), m.joints.ravel().astype(np.int64)),
                  m.weights.ravel())
        sets = {}
        for i in range(len(m.positions)):
            sets.setdefault(tuple(np.round(m.positions[i], 6)), set()).add(tuple(np.round(dense[i], 4)))
        return sum(len(v) > 1 for v in sets.values())

    assert split_influences(b) <= split_influences(a)
    # the untouched vertices skin exactly as before, at any frame of the clip (a file may hold copies of one
    # position with different influences, so a vertex is matched by its position and its weights)
    def key(m, i):
        return tuple(np.round(m.positions[i], 6)) + tuple(np.round(m.weights[i], 5))

    where = {}
    for i in range(len(b.positions)):
        where.setdefault(key(b, i), i)
    idx = np.array([where.get(key(a, i), -1) for i in range(len(a.positions))])
    kept = idx >= 0
    assert kept.mean() > 0.8
    ska, skb = Skeleton(a), Skeleton(b)
    oa, ob = np.empty_like(a.positions), np.empty_like(b.positions)
    size = np.ptp(a.positions, axis=0).max()
    for t in (0.0, 0.37, a.clips[0].duration * 0.8):
        skin_kernel(a.positions, a.joints, a.weights, ska.pose(0, t), oa)
        skin_kernel(b.positions, b.joints, b.weights, skb.pose(0, t), ob)
        assert np.abs(oa[kept] - ob[idx[kept]]).max() <= 1e-6 * size
        # and every vertex, new ones included, matches a reference skinning of the torn rest mesh
        np.testing.assert_allclose(ob, skin_reference(b.positions, b.joints, b.weights, skb.pose(0, t)),
                                   atol=1e-9 * size)
    # the input's seam splits are kept: away from the cut, every input vertex (position and UV: the copies of
    # a seam differ by UV) is still a vertex of its own in the output
    def vertex_uv(m):
        uv = np.zeros((len(m.positions), 2))
        uv[m.faces.ravel()] = m.corner["uv"].reshape(-1, 2)
        return uv

    ua, ub = vertex_uv(a), vertex_uv(b)
    out_keys = {tuple(np.round(b.positions[i], 6)) + tuple(np.round(ub[i], 6)) for i in range(len(b.positions))}
    in_keys = [tuple(np.round(a.positions[i], 6)) + tuple(np.round(ua[i], 6)) for i in range(len(a.positions))]
    assert np.mean([k in out_keys for k in in_keys]) > 0.8
    assert len(b.positions) - len(np.unique(b.positions, axis=0)) >= 0.8 * (
        len(a.positions) - len(np.unique(a.positions, axis=0)))  # as many split copies as the input had
    assert trimesh.load(str(out)).geometry  # an ordinary reader opens it too


def test_a_skinned_model_is_written_as_glb(tmp_path, capsys):
    from lacero_server.cli import main

    src = shared_model("rigged/RiggedSimple.glb")
    code = main(["tear", str(src), str(_cut(tmp_path, **CUTS["RiggedSimple.glb"])), "--out", str(tmp_path / "x.obj")])
    assert code == 2 and "written as .glb" in capsys.readouterr().err
    assert not list(tmp_path.glob("x.*"))


def _overwrite(g, accessor: int, value: float, rows: slice = slice(0, 1)) -> None:
    """Set float32 rows of an accessor (a tightly packed one) in the glb's binary blob to ``value``."""
    acc = g.accessors[accessor]
    view = g.bufferViews[acc.bufferView]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    blob = bytearray(g.binary_blob())
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    data = np.frombuffer(blob, np.float32, acc.count * width, start).reshape(acc.count, width).copy()
    data[rows] = value
    blob[start: start + data.nbytes] = data.tobytes()
    g.set_binary_blob(bytes(blob))


def _first_channel(g, path: str) -> int:
    """The output accessor of the first animation channel that drives ``path``."""
    anim = g.animations[0]
    ch = next(c for c in anim.channels if c.target.path == path)
    return anim.samplers[ch.sampler].output


def _a_joint(g):
    return g.nodes[g.skins[0].joints[0]]


@pytest.mark.parametrize("break_it, needle", [
    (lambda g: g.skins[0].joints.append(99), "IndexError"),  # a joint that is no node
    (lambda g: setattr(g.nodes[next(i for i, n in enumerate(g.nodes) if n.skin is not None)], "scale",
                       [0.0, 0.0, 0.0]), "Singular"),  # the mesh node flattened to nothing
    # data that would pose the model at NaN (a session sends the posed vertices to its clients)
    (lambda g: _overwrite(g, g.skins[0].inverseBindMatrices, np.nan), "inverse bind matrix of joint 0"),
    (lambda g: _overwrite(g, g.skins[0].inverseBindMatrices, 0.0, slice(1, 2)), "inverse bind matrix of joint 1"),
    (lambda g: setattr(_a_joint(g), "matrix", [1.0, 0.0, 0.0]), "not 16 finite numbers"),
    (lambda g: setattr(_a_joint(g), "translation", [0.0, 1.0]), "malformed or non-finite translation"),
    (lambda g: setattr(_a_joint(g), "rotation", [0.0, 0.0, 0.0, 0.0]), "zero quaternion"),
    (lambda g: _overwrite(g, _first_channel(g, "translation"), np.inf), "not finite"),
    (lambda g: _overwrite(g, _first_channel(g, "rotation"), 0.0), "animation 0 rotates by a zero quaternion"),
])
def test_a_broken_skinned_glb_gets_one_line_naming_it(tmp_path, capsys, break_it, needle):
    from lacero_server.cli import main

    g = pygltflib.GLTF2().load(str(shared_model("rigged/RiggedSimple.glb")))
    break_it(g)
    bad = tmp_path / "broken.glb"
    g.save_binary(str(bad))
    out = tmp_path / "torn.glb"
    capsys.readouterr()
    assert main(["tear", str(bad), str(_cut(tmp_path, **CUTS["RiggedSimple.glb"])), "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and str(bad) in err[0] and needle in err[0], err
    assert not out.exists()


def test_a_gltf_with_its_buffer_in_a_bin_file_reads_and_tears_like_the_glb(tmp_path):
    from lacero_server.cli import main

    src = shared_model("rigged/CesiumMan.glb")
    g = pygltflib.GLTF2().load(str(src))
    (tmp_path / "man.bin").write_bytes(g.binary_blob())
    g.buffers[0].uri = "man.bin"
    gltf = tmp_path / "man.gltf"
    gltf.write_text(g.to_json())
    a, b = load_gltf(src), load_gltf(gltf)
    for name in ("positions", "faces", "joints", "weights", "inverse_bind", "node_trs"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    out = tmp_path / "torn.glb"
    assert main(["tear", str(gltf), str(_cut(tmp_path, **CUTS["CesiumMan.glb"])), "--out", str(out)]) == 0
    torn = load_gltf(out)
    assert len(torn.faces) > len(a.faces) and len(torn.clips[0].channels) == len(a.clips[0].channels)
