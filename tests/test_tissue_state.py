"""The tissue state's compiled slot reservation and record application against slow, obvious twins."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lacero_protocol.change import ChangeRecord, apply_topology
from lacero_server.mesh.tissue import TissueMesh, interpolate_linear_reference


def reserve_reference(n, freed, free_list, face_alive, face_high):
    """Slots for n faces: ``freed`` first, then the free list popped from its end (dropping slots alive again
    or taken already), then fresh slots from face_high. Returns (slots, the free list left)."""
    out = [int(f) for f in freed[:n]]
    free = list(free_list)
    while len(out) < n and free:
        f = free.pop()
        if not face_alive[f] and f not in out:
            out.append(f)
    fresh = face_high
    while len(out) < n:
        out.append(fresh)
        fresh += 1
    return out, free


def random_change(rng, mesh: TissueMesh) -> ChangeRecord:
    """Remove some live faces, add vertices, write faces into reserved slots (as a tear step would)."""
    alive = mesh.alive_faces()
    removed = rng.choice(alive, size=min(len(alive), int(rng.integers(0, 6))), replace=False).astype(np.int32)
    nnew = int(rng.integers(0, 4))
    vids = mesh.reserve_vertices(nnew)
    nout = int(rng.integers(0, 9))
    fids = mesh.reserve_faces(nout, removed)
    nv = mesh.vertex_count + nnew
    return ChangeRecord(mesh.version + 1, vids, rng.normal(size=(nnew, 3)), removed, fids,
                        rng.integers(0, nv, size=(nout, 3)).astype(np.int32), np.zeros(nout, np.int32),
                        np.zeros((nout, 3, 3)))


@pytest.mark.parametrize("seed", range(6))
def test_compiled_apply_and_reservation_match_their_twins(seed):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(12, 3))
    faces = rng.integers(0, 12, size=(10, 3))
    mesh = TissueMesh(pos, faces, spare=0.2)  # small capacity, so the arrays and the free stack grow
    twin_pos, twin_fv, twin_alive = mesh.vertex_pos.copy(), mesh.face_vert.copy(), mesh.face_alive.copy()
    twin_free: list[int] = []
    deepest = 0
    for _ in range(200):
        alive_before = mesh.face_alive.copy()
        high_before = mesh.face_high
        record = random_change(rng, mesh)
        expect, twin_free = reserve_reference(len(record.face_ids), record.face_removed, twin_free, alive_before,
                                              high_before)
        assert record.face_ids.tolist() == expect
        assert len(set(expect)) == len(expect)
        taken = [f for f in expect if f < len(alive_before) and f not in set(record.face_removed.tolist())]
        assert not alive_before[taken].any()  # no live face is written over, except the ones it removes
        mesh.apply(record)
        # the twin: protocol's apply_topology on plain arrays, and the removed slots not written again freed
        need_v, need_f = record.vertex_capacity_needed(), record.face_capacity_needed()
        if need_v > len(twin_pos):
            twin_pos = np.concatenate([twin_pos, np.zeros((need_v - len(twin_pos), 3))])
        if need_f > len(twin_fv):
            twin_fv = np.concatenate([twin_fv, np.zeros((need_f - len(twin_fv), 3), np.int32)])
            twin_alive = np.concatenate([twin_alive, np.zeros(need_f - len(twin_alive), bool)])
        apply_topology(record, twin_pos, twin_fv, twin_alive)
        twin_free += [int(f) for f in record.face_removed if not twin_alive[f]]
        k = len(twin_alive)
        assert np.array_equal(mesh.face_alive[:k], twin_alive) and not mesh.face_alive[k:].any()
        live = np.flatnonzero(twin_alive)
        assert np.array_equal(mesh.face_vert[live], twin_fv[live])
        assert np.array_equal(mesh.vertex_pos[: mesh.vertex_count], twin_pos[: mesh.vertex_count])
        assert mesh.free_stack[: mesh.nfree].tolist() == twin_free  # the stack, entry for entry
        deepest = max(deepest, mesh.nfree)
    assert mesh.face_capacity > 12 and deepest > 3  # it grew, and slots were freed and taken again


@pytest.mark.parametrize("seed", range(4))
def test_written_corners_are_their_roots_combined_even_where_a_root_slot_is_written(seed):
    """Float64 attributes are interpolated and written in one compiled pass, the others (here float32) through
    numpy: either way each written corner is its root's corners, as they were before the record, combined with
    its coordinates (normals renormalised), also where a slot written is another written face's root; every
    other face keeps its corners."""
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(12, 3))
    faces = rng.integers(0, 12, size=(10, 3))
    attrs = {"uv": rng.random((10, 3, 2)), "normal": rng.normal(size=(10, 3, 3)),
             "colour": rng.random((10, 3, 4)).astype(np.float32)}
    mesh = TissueMesh(pos, faces, attrs, spare=0.2)
    reused = 0
    for _ in range(150):
        record = random_change(rng, mesh)
        m = len(record.face_ids)
        root = rng.choice(mesh.alive_faces(), m).astype(np.int32)
        bary = rng.random((m, 3, 3))
        bary /= bary.sum(axis=-1, keepdims=True)
        record = dataclasses.replace(record, face_root=root, face_bary=bary)
        reused += len(set(record.face_ids.tolist()) & set(root.tolist()))
        before = {name: arr.copy() for name, arr in mesh.corner_attr.items()}
        kept = np.setdiff1d(mesh.alive_faces(), record.face_ids)
        mesh.apply(record)
        for name, arr in before.items():
            want = interpolate_linear_reference(arr, root, bary, name == "normal").astype(arr.dtype)
            got = mesh.corner_attr[name][record.face_ids]
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-14 if arr.dtype == np.float64 else 1e-6)
            assert np.array_equal(mesh.corner_attr[name][kept], arr[kept])
    assert reused > 10 and mesh.face_capacity > 12  # slots that were roots were written; the arrays grew


def test_a_freed_slot_is_taken_again_before_a_fresh_one():
    mesh = TissueMesh(np.eye(3), [[0, 1, 2], [0, 2, 1], [1, 0, 2]])
    gone = ChangeRecord(1, np.zeros(0, np.int32), np.zeros((0, 3)), np.array([1], np.int32),
                        np.zeros(0, np.int32), np.zeros((0, 3), np.int32), np.zeros(0, np.int32), np.zeros((0, 3, 3)))
    mesh.apply(gone)
    assert mesh.free_stack[: mesh.nfree].tolist() == [1]
    assert mesh.reserve_faces(2, np.zeros(0, np.int32)).tolist() == [1, 3]


def number_reference(out_fvert, out_froot, out_lip_v, base, face_vert, removed, face_origin, face_ids, nlip):
    """The engine's numbering of a plan, one obvious numpy expression per output: (fv, froot, root_corners,
    removed_corners, lip_slots)."""
    def slot(v):
        return np.where(v >= 0, v, base - v).astype(np.int32)

    nout = len(face_ids)
    froot = out_froot[:nout]
    origin = face_origin[froot]
    face_origin[face_ids] = origin
    return (slot(out_fvert[:nout]), froot.astype(np.int32), face_vert[froot].astype(np.int32),
            face_vert[removed].astype(np.int32), slot(out_lip_v[:nlip]))


@pytest.mark.parametrize("seed", range(5))
def test_compiled_numbering_matches_its_twin(seed):
    from lacero_server.tear.engine import number_kernel

    rng = np.random.default_rng(seed)
    face_vert = rng.integers(0, 500, (300, 3)).astype(np.int32)
    nout, nrem, nlip, base = (int(rng.integers(0, 40)), int(rng.integers(0, 20)), int(rng.integers(0, 30)), 499)
    cap = 64  # the buffers are longer than what the plan wrote, as the engine's are
    out_fvert = np.where(rng.random((cap, 3)) < 0.3, -rng.integers(1, 30, (cap, 3)),
                         rng.integers(0, 500, (cap, 3))).astype(np.int64)
    out_froot = rng.integers(0, 300, cap).astype(np.int64)
    removed = rng.choice(300, nrem, replace=False).astype(np.int32)
    out_lip_v = np.where(rng.random(cap) < 0.5, -rng.integers(1, 30, cap), rng.integers(0, 500, cap)).astype(np.int64)
    # written faces go to slots that are also some faces' roots: each root's origin must be read before any write
    face_ids = rng.permutation(400)[:nout].astype(np.int32)
    face_origin = rng.integers(0, 300, 400).astype(np.int32)
    want_origin = face_origin.copy()
    # filled in place; garbage beforehand, so a row the kernel skipped would show
    got = (np.full((nout, 3), -7, np.int32), np.full(nout, -7, np.int32), np.full((nout, 3), -7, np.int32),
           np.full((nrem, 3), -7, np.int32), np.full(nlip, -7, np.int32))
    number_kernel(out_fvert, out_froot, out_lip_v, base, face_vert, removed, face_origin, face_ids, *got)
    want = number_reference(out_fvert, out_froot, out_lip_v, base, face_vert, removed, want_origin, face_ids, nlip)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and np.array_equal(g, w)
    assert np.array_equal(face_origin, want_origin)


def random_plan(rng, mesh: TissueMesh, cap: int = 64):
    """Output buffers as plan_step leaves them (longer than its counts; rows past them are garbage): removed
    live faces, new vertices numbered -k-1, written faces over old and new vertices with their roots among the
    removed faces, lips. Returns (buffers, nnew, nout, nrem, nlip)."""
    alive = mesh.alive_faces()
    nrem = int(rng.integers(1, min(len(alive), 6) + 1))
    nnew, nout, nlip = int(rng.integers(0, 5)), int(rng.integers(0, 12)), int(rng.integers(0, 4))
    out_removed = rng.integers(-9, 9, cap).astype(np.int64)
    out_removed[:nrem] = rng.choice(alive, nrem, replace=False)
    out_vpos = rng.normal(size=(cap, 3))
    old = rng.integers(0, mesh.vertex_count, (cap, 3))
    new = -rng.integers(1, nnew + 1, (cap, 3)) if nnew else old
    out_fvert = np.where(rng.random((cap, 3)) < 0.4, new, old).astype(np.int64)
    out_froot = rng.choice(out_removed[:nrem], cap).astype(np.int64)
    out_fbary = rng.random((4 * cap, 3, 3))
    out_lip_v = np.where(rng.random(cap) < 0.5, new[:, 0], old[:, 0]).astype(np.int64)
    return (out_vpos, out_fvert, out_froot, out_fbary, out_removed, out_lip_v), nnew, nout, nrem, nlip


@pytest.mark.parametrize("seed", range(4))
def test_the_engines_one_call_commit_is_reserve_number_apply_and_insert(seed):
    """commit_plan (one compiled call) gives the record, the mesh, the free stack, the face origins and the grid
    that TissueMesh.reserve_faces, number_kernel, TissueMesh.apply and FaceGrid.insert give one after the other,
    also when the mesh, its free stack and the origins must grow first (small capacity), and with corner
    attributes (interpolated after the topology is in)."""
    from lacero_server.tear.engine import commit_plan, number_kernel
    from lacero_server.tear.grid import FaceGrid

    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(12, 3))
    faces = rng.integers(0, 12, size=(10, 3))
    attrs = {"uv": rng.random((10, 3, 2)), "colour": rng.random((10, 3, 4)).astype(np.float32)}
    fused, twin = TissueMesh(pos, faces, attrs, spare=0.2), TissueMesh(pos, faces, attrs, spare=0.2)
    grids = [FaceGrid(m.vertex_pos, m.face_vert, m.face_alive, cell=0.5) for m in (fused, twin)]
    origins = [np.arange(fused.face_capacity, dtype=np.int32) for _ in range(2)]
    grew = deepest = 0
    for _ in range(120):
        buffers, nnew, nout, nrem, nlip = random_plan(rng, twin)
        out_vpos, out_fvert, out_froot, out_fbary, out_removed, out_lip_v = buffers
        cap_before = fused.face_capacity
        record, root_corners, removed_corners, lip_slots, origins[0] = commit_plan(
            fused, grids[0], origins[0], *buffers, nnew, nout, nrem, nlip)
        grew += fused.face_capacity > cap_before
        # the twin, step by step (as the engine did before commit_kernel)
        removed = out_removed[:nrem].astype(np.int32)
        fids = twin.reserve_faces(nout, removed)
        if twin.face_high + nout > len(origins[1]):
            grown = np.arange(max(twin.face_high + nout, twin.face_capacity), dtype=np.int32)
            grown[: len(origins[1])] = origins[1]
            origins[1] = grown
        base = twin.vertex_count - 1
        want = (np.empty((nout, 3), np.int32), np.empty(nout, np.int32), np.empty((nout, 3), np.int32),
                np.empty((nrem, 3), np.int32), np.empty(nlip, np.int32))
        number_kernel(out_fvert, out_froot, out_lip_v, base, twin.face_vert, removed, origins[1], fids, *want)
        twin_record = ChangeRecord(twin.version + 1, np.arange(base + 1, base + 1 + nnew, dtype=np.int32),
                                   out_vpos[:nnew].copy(), removed, fids, want[0], want[1], out_fbary[:nout].copy())
        twin.apply(twin_record)
        grids[1].insert(twin.vertex_pos, twin.face_vert, twin.face_alive, fids)
        for name in ("version", "vertex_ids", "vertex_pos", "face_removed", "face_ids", "face_vert", "face_root",
                     "face_bary"):
            got, expect = getattr(record, name), getattr(twin_record, name)
            assert np.array_equal(got, expect) and np.asarray(got).dtype == np.asarray(expect).dtype, name
        for got, expect in zip((root_corners, removed_corners, lip_slots), want[2:]):
            assert np.array_equal(got, expect)
        n = twin.face_high
        assert (fused.vertex_count, fused.face_high, fused.version) == (twin.vertex_count, n, twin.version)
        assert np.array_equal(fused.vertex_pos[: fused.vertex_count], twin.vertex_pos[: twin.vertex_count])
        assert np.array_equal(fused.face_alive[:n], twin.face_alive[:n])
        live = fused.alive_faces()
        assert np.array_equal(fused.face_vert[live], twin.face_vert[live])
        for name in attrs:
            assert np.array_equal(fused.corner_attr[name][live], twin.corner_attr[name][live])
        assert fused.free_stack[: fused.nfree].tolist() == twin.free_stack[: twin.nfree].tolist()
        deepest = max(deepest, fused.nfree)
        assert np.array_equal(origins[0][:n], origins[1][:n])
        a, b = grids  # the same faces entered in the same order: the same tables
        assert a.nentries == b.nentries and np.array_equal(a.cells, b.cells) and np.array_equal(a.head, b.head)
        assert np.array_equal(a.entry_face[: a.nentries], b.entry_face[: b.nentries])
        assert np.array_equal(a.entry_next[: a.nentries], b.entry_next[: b.nentries])
    assert grew >= 2 and deepest > 3  # it grew, and slots were freed and taken again
