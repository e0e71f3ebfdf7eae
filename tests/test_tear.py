"""Tear engine: invariants on meshes built in code (and the shared models when present)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from lacero_server.mesh.default_tissue import slab
from lacero_server.mesh.tissue import TissueMesh
from lacero_server.tear.engine import BladeSample, TearEngine
from lacero_server.tolerances import Tolerances
from meshcheck import (assert_original_vertices_unmoved, assert_valid, boundary_edge_count, creased,
                       edge_counts, icosphere, line, live, shared_model, sheet, sliver_count, tear, thin_sheet,
                       isolated_face_count, vertical_stroke)


def curved_path(n=40, x0=-0.04, x1=0.04, amp=0.01):
    xs = np.linspace(x0, x1, n)
    return [(x, amp * math.sin(2 * math.pi * (x - x0) / (x1 - x0))) for x in xs]



def distance_to_polyline(xy, poly):
    """Distance of each 2-D point in ``xy`` to the polyline ``poly`` (n, 2)."""
    d = np.full(len(xy), np.inf)
    for a, c in zip(poly[:-1], poly[1:]):
        ab = c - a
        t = np.clip(((xy - a) @ ab) / (ab @ ab), 0, 1)
        d = np.minimum(d, np.linalg.norm(xy - (a + t[:, None] * ab), axis=1))
    return d

def lips(mesh: TissueMesh, faces_in=None):
    """Vertices on the boundary of the live mesh that were not on the input's boundary."""
    pos, faces = live(mesh)
    uniq, count = edge_counts(faces)
    b = np.unique(uniq[count == 1])
    if faces_in is not None:
        u_in, c_in = edge_counts(np.asarray(faces_in))
        b = np.setdiff1d(b, np.unique(u_in[c_in == 1]))
    return b


def assert_sides_share_nothing(mesh, normal, offset, region_lo, region_hi, tol):
    """No vertex on the cut plane (inside the cut's bounding box) has faces on both sides of it."""
    pos, faces = live(mesh)
    cen = pos[faces].mean(axis=1)
    s_face = cen @ normal - offset
    on_plane = np.abs(pos @ normal - offset) <= tol
    inside = np.all((pos >= region_lo) & (pos <= region_hi), axis=1)
    for v in np.flatnonzero(on_plane & inside):
        f = np.flatnonzero((faces == v).any(axis=1))
        if len(f) == 0:
            continue
        sides = np.sign(s_face[f][np.abs(s_face[f]) > 1e-12])
        assert len(np.unique(sides)) <= 1, f"vertex {v} at {pos[v]} is shared by both sides of the tear"


# -- width 0 ---------------------------------------------------------------------------------------------------


def test_straight_slit_on_closed_slab_has_one_opening_and_separates_sides():
    pos, faces = slab()
    path = line((-0.03, 0.001), (0.03, 0.001), 0.002)
    mesh, engine, _ = tear(pos, faces, vertical_stroke(path, -0.004, 0.02))
    p, f = assert_valid(mesh, pos, faces)
    assert_original_vertices_unmoved(mesh, pos)
    # the slit is one closed boundary loop along y = 0.001 on the top surface, from x = -0.03 to 0.03
    b = lips(mesh, faces)
    assert len(b) > 20
    assert np.allclose(p[b, 1], 0.001, atol=engine.tol.snap_cap)
    assert np.allclose(p[b, 2], 0.0)
    assert p[b, 0].min() == pytest.approx(-0.03, abs=engine.tol.snap_cap)
    assert p[b, 0].max() == pytest.approx(0.03, abs=engine.tol.snap_cap)
    tm = trimesh.Trimesh(p, f, process=False)
    assert tm.euler_number == 1  # a closed surface (2) with one hole
    assert_sides_share_nothing(mesh, np.array([0, 1.0, 0]), 0.001, np.array([-0.0299, -1, -1]),
                               np.array([0.0299, 1, 1]), engine.tol.snap_cap)
    # the slit's two ends stay single vertices; an interior point has a copy on each lip, or only one where the
    # other lip dropped it from a straight stretch
    key = [tuple(r) for r in np.round(p[b], 12)]
    counts = {k: key.count(k) for k in key}
    assert max(counts.values()) == 2
    ends = [min(counts, key=lambda k: k[0]), max(counts, key=lambda k: k[0])]
    assert [counts[k] for k in ends] == [1, 1]


def test_many_small_steps_cut_the_same_line_as_one_step():
    pos, faces = sheet()
    path = [(-0.035, -0.01), (0.035, 0.012)]
    one, e1, _ = tear(pos, faces, vertical_stroke(path, -0.003, 0.01))
    fine_path = line(path[0], path[1], 0.0012)
    assert len(fine_path) >= 60
    many, e2, _ = tear(pos, faces, vertical_stroke(fine_path, -0.003, 0.01))
    assert_valid(one, pos, faces)
    assert_valid(many, pos, faces)
    p1, p2 = live(one)[0], live(many)[0]
    b1, b2 = lips(one, faces), lips(many, faces)
    d = np.array(path[1]) - np.array(path[0])
    nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    # both cuts lie on the same line, within the snap tolerance
    for p, b, e in ((p1, b1, e1), (p2, b2, e2)):
        off = (p[b, :2] - path[0]) @ nrm
        assert np.abs(off).max() <= e.tol.snap_cap
    # and cover the same extent of it
    along1 = (p1[b1, :2] - path[0]) @ (d / np.linalg.norm(d))
    along2 = (p2[b2, :2] - path[0]) @ (d / np.linalg.norm(d))
    assert along1.min() == pytest.approx(along2.min(), abs=2 * e1.tol.snap_cap)
    assert along1.max() == pytest.approx(along2.max(), abs=2 * e1.tol.snap_cap)
    # every crossing of a sheet edge appears in both
    nearest = np.linalg.norm(p1[b1][:, None, :] - p2[b2][None, :, :], axis=-1).min(axis=1)
    # each cut may snap a crossing by up to the snap cap, in opposite directions
    assert nearest.max() <= 2 * e1.tol.snap_cap, "the one-step cut has crossings the 60-step cut lacks"
    # and the 60-step cut has hardly more points: those where one step ended and the next began inside an input
    # face are dropped (82 and 85 lip vertices; 104 before points were dropped; the sheet has no normals, which
    # would limit how far the faces written there may extrapolate)
    assert len(b2) <= len(b1) + 4


def test_curved_stroke_follows_the_curve():
    pos, faces = slab()
    path = curved_path()
    mesh, engine, _ = tear(pos, faces, vertical_stroke(path, -0.004, 0.02))
    p, _ = assert_valid(mesh, pos, faces)
    b = lips(mesh, faces)
    # every lip vertex lies on the curve y = amp sin(...) within the chord error of 2 mm steps + snap
    x = p[b, 0]
    y_curve = 0.01 * np.sin(2 * np.pi * (x + 0.04) / 0.08)
    assert np.abs(p[b, 1] - y_curve).max() < 2e-4
    assert boundary_edge_count(live(mesh)[1]) > 50


def test_blade_outside_the_mesh_and_inactive_samples_tear_nothing():
    pos, faces = slab()
    far = vertical_stroke(line((0.2, 0.2), (0.3, 0.2), 0.002), -0.004, 0.02)
    above = vertical_stroke(line((-0.02, 0), (0.02, 0), 0.002), 0.001, 0.02)  # tip above the surface
    inactive = [BladeSample(s.tip, s.end, False) for s in vertical_stroke(line((-0.02, 0), (0.02, 0), 0.002),
                                                                           -0.004, 0.02)]
    for samples in (far, above, inactive):
        mesh, _, records = tear(pos, faces, samples)
        assert all(r.is_empty for r in records)
        assert mesh.face_count == len(faces)


def test_inactive_sample_ends_the_stroke_and_nothing_bridges_the_gap():
    pos, faces = sheet()
    s = vertical_stroke(line((-0.04, 0.0), (0.04, 0.0), 0.002), -0.003, 0.01)
    gap = [BladeSample(x.tip, x.end, not (15 <= i <= 25)) for i, x in enumerate(s)]
    mesh, engine, _ = tear(pos, faces, gap)
    p, f = assert_valid(mesh, pos, faces)
    b = lips(mesh, faces)
    x = p[b, 0]
    gap_lo, gap_hi = s[14].tip[0], s[26].tip[0]
    assert not ((x > gap_lo + engine.tol.snap_cap) & (x < gap_hi - engine.tol.snap_cap)).any()


def test_blade_that_does_not_move_tears_nothing_and_the_stroke_goes_on():
    pos, faces = sheet()
    s = vertical_stroke(line((-0.02, 0.0), (0.02, 0.0), 0.002), -0.003, 0.01)
    still = s[:5] + [s[4]] * 5 + s[5:]
    m1, _, _ = tear(pos, faces, s)
    m2, _, _ = tear(pos, faces, still)
    assert_valid(m2, pos, faces)
    assert np.array_equal(live(m1)[1], live(m2)[1])


def test_thin_part_tears_through_both_surfaces():
    pos, faces = thin_sheet()
    # a blade longer than the plate is thick, tip below the bottom surface
    s = vertical_stroke(line((-0.03, 0.0005), (0.03, 0.0005), 0.002), -0.004, 0.01)
    mesh, engine, _ = tear(pos, faces, s)
    p, f = assert_valid(mesh, pos, faces)
    b = lips(mesh, faces)
    assert set(np.round(p[b, 2], 9)) == {0.0, -0.002}
    tm = trimesh.Trimesh(p, f, process=False)
    assert tm.euler_number == 0  # two holes in a closed surface


def test_restart_on_an_existing_tear_and_cross_an_old_tear():
    pos, faces = slab()
    first = vertical_stroke(line((-0.03, 0.0), (0.0, 0.0), 0.002), -0.004, 0.02)
    again = vertical_stroke(line((0.0, 0.0), (0.03, 0.0), 0.002), -0.004, 0.02)  # restart at the old end
    crossing = vertical_stroke(line((-0.015, -0.02), (-0.015, 0.02), 0.002), -0.004, 0.02)
    mesh = TissueMesh(pos, faces)
    engine = TearEngine(mesh)
    for stroke in (first, again, crossing):
        for x in stroke:
            engine.step(x)
        engine.end_stroke()
    p, f = assert_valid(mesh, pos, faces)
    tm = trimesh.Trimesh(p, f, process=False)
    # the restart continues the slit (one opening); the cross splits nothing off: still one boundary loop
    assert tm.euler_number == 1
    b = lips(mesh, faces)
    on_first = np.abs(p[b, 1]) <= engine.tol.snap_cap
    on_cross = np.abs(p[b, 0] + 0.015) <= engine.tol.snap_cap
    assert (on_first | on_cross).all()
    assert p[b[on_first], 0].max() == pytest.approx(0.03, abs=engine.tol.snap_cap)
    assert p[b[on_cross], 1].min() == pytest.approx(-0.02, abs=engine.tol.snap_cap)


def test_grazing_blade_keeps_the_mesh_valid():
    pos, faces = icosphere(4, 0.05)
    # the tip skims just under the top of the sphere
    s = vertical_stroke(line((-0.02, 0.0), (0.02, 0.0), 0.001), 0.0499, 0.02)
    mesh, _, _ = tear(pos, faces, s)
    assert_valid(mesh, pos, faces)


RANDOM_MESHES = {"sphere": lambda: icosphere(3, 0.05), "creased": creased, "thin plate": thin_sheet}


def random_blades(pos, rng, strokes=6):
    """The blades of :func:`random_strokes` over a mesh with vertices ``pos``: for each stroke (drawn as it is
    reached), the list of (tip, end) of its 2 mm steps."""
    lo, hi = pos.min(0), pos.max(0)
    for _ in range(strokes):
        a = lo + (hi - lo) * rng.uniform(0.2, 0.8, 3)
        b = lo + (hi - lo) * rng.uniform(0.2, 0.8, 3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        length = float((hi - lo).max())
        tips = [np.asarray(pnt) - 0.5 * length * axis for pnt in line(a, b, 0.002)]
        yield [(tip, tip + length * axis) for tip in tips]


def random_strokes(mesh_fn, rng, width=0.0, strokes=6, results=None, corner_attr=None):
    """Six straight strokes in 2 mm steps between random points, each with a random blade direction; each step's
    StepResult goes into ``results`` when a list is given."""
    pos, faces = mesh_fn()
    mesh = TissueMesh(pos, faces, corner_attr)
    engine = TearEngine(mesh, width=width)
    for stroke in random_blades(pos, rng, strokes):
        for tip, end in stroke:
            r = engine.step(BladeSample(tip, end, True))
            if results is not None:
                results.append(r)
        engine.end_stroke()
    return mesh, engine, pos, faces


def test_random_strokes_keep_every_invariant():
    rng = np.random.default_rng(7)
    for mesh_fn in RANDOM_MESHES.values():
        mesh, engine, pos, faces = random_strokes(mesh_fn, rng)
        # A cut that ends or crosses within a few snap caps of the long edge of a thin face (one an earlier step
        # made, whose corners are fixed for this one) leaves pieces no Steiner point inside that face mends: the
        # long edge is split then (see kernels.py, "caps"). Before that, 1 on the sphere and 3 on the creased
        # box remained (before Steiner points: 1, 12, 2 with the thin plate). More seeds:
        # test_random_strokes_over_many_seeds_keep_every_invariant.
        assert_valid(mesh, pos, faces)
        assert_original_vertices_unmoved(mesh, pos)
        assert engine.defects == 0


def new_slivers(mesh, pos, faces) -> int:
    return sliver_count(*live(mesh)) - sliver_count(pos, faces)


def strokes_with_finer_snaps_or_not(mesh_fn, seed, width):
    """The tests' random strokes (seed ``seed``) over ``mesh_fn()``, torn by an engine with finer snaps to try
    and by one without: the two engines."""
    engines = []
    for finer in (True, False):
        pos, faces = mesh_fn()
        engine = TearEngine(TissueMesh(pos, faces), width=width)
        if not finer:
            engine._replan_tols = []
        for stroke in random_blades(pos, np.random.default_rng(seed)):
            for tip, end in stroke:
                engine.step(BladeSample(tip, end, True))
            engine.end_stroke()
        engines.append(engine)
    return engines


def test_a_step_that_would_leave_a_sliver_is_planned_again_with_finer_snaps():
    """Random strokes over the shared bunny (seed 5, width 0): one step's plan with the mesh's snaps writes a
    face under 1 degree that stays to the end; planned again with finer snaps, it writes none, and nothing else
    is lost. Without the second plan (an engine with no other snaps to try), the face is left. (The thin plate
    with seed 41 showed this until width-0 tears shaved caps at old lips, which mends its face in the first
    plan; no generated mesh over seeds 0-299 shows it now.)"""
    tm = trimesh.load(shared_model("bunny_3365.obj"), process=False)
    pos, faces = np.asarray(tm.vertices, float), np.asarray(tm.faces)
    found = {}
    for finer, engine in zip((True, False), strokes_with_finer_snaps_or_not(lambda: (pos, faces), 5, 0.0)):
        assert engine.defects == 0
        found[finer] = (new_slivers(engine.mesh, pos, faces), engine.replanned, engine.slivers_left)
        if finer:
            assert_valid(engine.mesh, pos, faces)
            assert_original_vertices_unmoved(engine.mesh, pos)
    assert found[True] == (0, 1, 0)
    assert found[False][0] == 1 and found[False][2] == 1


def test_a_step_no_finer_snap_mends_keeps_the_plan_with_the_meshs_own_snaps():
    """Random strokes over the creased box (seed 8, width 2 mm): one step's plan writes a face under 1 degree
    and so does every finer plan, none fewer. The engine keeps the first plan (the mesh's own snaps), not the
    last it made: the run ends exactly as with no finer snaps to try (a mutation that keeps the last plan
    leaves the tissue otherwise)."""
    engine, without = strokes_with_finer_snaps_or_not(creased, 8, 0.002)
    (pos_a, faces_a), (pos_b, faces_b) = live(engine.mesh), live(without.mesh)
    assert (engine.replanned, engine.slivers_left) == (1, 1)
    assert np.array_equal(pos_a, pos_b) and np.array_equal(faces_a, faces_b)


def test_finer_tolerances_scale_every_snap_and_nothing_else():
    tol = Tolerances.for_extent(0.12)
    half = tol.finer(0.5)
    assert (half.snap_base, half.snap_rel, half.snap_cap, half.plane) == (
        tol.snap_base * 0.5, tol.snap_rel * 0.5, tol.snap_cap * 0.5, tol.plane * 0.5)
    assert (half.extent, half.motion) == (tol.extent, tol.motion)
    assert tol.finer(1.0) == tol
    for bad in (0.0, -0.5, 1.5, math.nan):
        with pytest.raises(ValueError, match="factor must be in"):
            tol.finer(bad)


def test_scaled_tolerances_scale_each_snap_by_its_own_factor_and_keep_the_cap_under_a_thousandth():
    tol = Tolerances.for_extent(0.12)
    t = tol.scaled(1.1, 0.1, 0.5)
    assert (t.snap_base, t.snap_cap, t.plane, t.snap_rel) == (
        tol.snap_base * 1.1, tol.snap_cap * 1.1, tol.plane * 0.1, tol.snap_rel * 0.5)
    assert (t.extent, t.motion) == (tol.extent, tol.motion)
    assert t.snap_cap < 1e-3 * t.extent
    with pytest.raises(ValueError, match="0.001 of the extent"):
        tol.scaled(1.2, 1.0, 1.0)
    for bad in ((0.0, 1.0, 1.0), (1.0, -1.0, 1.0), (1.0, 1.0, math.nan), (1.0, math.inf, 1.0)):
        with pytest.raises(ValueError, match="factors must be positive and finite"):
            tol.scaled(*bad)


def test_an_engine_with_a_snap_cap_near_the_limit_plans_again_under_it():
    """Custom tolerances whose snap cap is 0.00095 of the extent (allowed): the engine's other plans, one of
    them 1.1 times as far for the mesh's own snaps, keep their caps under 0.001 of the extent."""
    from dataclasses import replace

    pos, faces = icosphere(2, 0.05)
    tol = Tolerances.for_extent(0.1)
    engine = TearEngine(TissueMesh(pos, faces), tolerances=replace(tol, snap_cap=0.95e-3 * tol.extent))
    caps = [t.snap_cap for t in engine._replan_tols]
    assert max(caps) < 1e-3 * tol.extent and max(caps) > engine.tol.snap_cap


def test_a_step_no_finer_snap_mends_is_planned_with_a_finer_plane_snap():
    """Random strokes on the shared bunny (seed 52, width 0): a step cuts an input face that earlier steps left
    full of faces of about 1 degree, and every finer snap of FINER_SNAPS writes one under 1 degree there, which
    stays to the end. A plane snap a tenth of the mesh's (OTHER_SNAPS) mends it; without OTHER_SNAPS the face
    is left."""
    from lacero_server.tear.engine import FINER_SNAPS

    tm = trimesh.load(shared_model("bunny_3365.obj"), process=False)
    pos, faces = np.asarray(tm.vertices, float), np.asarray(tm.faces)
    found = {}
    for other in (True, False):
        engine = TearEngine(TissueMesh(pos, faces))
        if not other:
            engine._replan_tols = engine._replan_tols[:len(FINER_SNAPS)]
        for stroke in random_blades(pos, np.random.default_rng(52)):
            for tip, end in stroke:
                engine.step(BladeSample(tip, end, True))
            engine.end_stroke()
        assert engine.defects == 0
        found[other] = (new_slivers(engine.mesh, pos, faces), engine.slivers_left)
        if other:
            assert_valid(engine.mesh, pos, faces)
            assert_original_vertices_unmoved(engine.mesh, pos)
    assert found[True] == (0, 0)
    assert found[False][0] >= 1 and found[False][1] >= 1


def test_corner_normals_at_a_vertex_agree_after_random_strokes():
    """A sphere's vertex normals as a per-corner attribute, torn by random strokes at both widths over eight
    seeds: every corner at one vertex carries the same normal, within 0.1 degree (0.08 measured). Faces written
    where a point was dropped take theirs from a root they may lie outside of: extrapolated renormalised
    normals drift with the distance (1.25 degrees here before a tissue with normals limited it; 1e-6 before
    points were dropped)."""
    pos, faces = icosphere(3, 0.05)
    normal = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    worst = 0.0
    for seed in range(100, 108):
        for width in (0.0, 0.002):
            rng = np.random.default_rng(seed)
            mesh, _, _, _ = random_strokes(lambda: (pos, faces), rng, width, corner_attr={"normal": normal[faces]})
            alive = mesh.alive_faces()
            corners = mesh.corner_attr["normal"][alive].reshape(-1, 3)
            verts = mesh.face_vert[alive].ravel()
            order = np.argsort(verts, kind="stable")
            verts, corners = verts[order], corners[order]
            first = corners[np.searchsorted(verts, verts)]  # the first corner listed at the same vertex
            cos = np.einsum("ij,ij->i", corners, first) / (np.linalg.norm(corners, axis=1)
                                                           * np.linalg.norm(first, axis=1))
            worst = max(worst, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max()))
    assert worst < 0.1


def test_corner_skin_weights_at_a_vertex_agree_after_random_strokes():
    """Skin weights over four joints that vary linearly across the sphere, torn by random strokes: with no more
    than four influences nothing is cut off, so interpolation is linear and every corner at one vertex carries
    the same weights, also on faces written where a point was dropped, whose corners extrapolate."""
    pos, faces = icosphere(3, 0.05)
    u = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    weights = np.stack([0.25 + 0.2 * u[:, 0], 0.25 - 0.2 * u[:, 0], 0.25 + 0.2 * u[:, 1], 0.25 - 0.2 * u[:, 1]], 1)
    joints = np.broadcast_to(np.arange(4), (len(faces), 3, 4)).copy()
    outside = 0
    for seed in range(100, 104):
        for width in (0.0, 0.002):
            results = []
            mesh, _, _, _ = random_strokes(lambda: (pos, faces), np.random.default_rng(seed), width, results=results,
                                           corner_attr={"joints": joints, "weights": weights[faces]})
            outside += sum(int((r.record.face_bary < -1e-9).sum()) for r in results)
            alive = mesh.alive_faces()
            verts = mesh.face_vert[alive].ravel()
            w = mesh.corner_attr["weights"][alive].reshape(-1, 4)
            j = mesh.corner_attr["joints"][alive].reshape(-1, 4)
            order = np.argsort(j, axis=1, kind="stable")  # the same joint in the same column
            w = np.take_along_axis(w, order, axis=1)
            np.testing.assert_array_equal(np.take_along_axis(j, order, axis=1), np.broadcast_to(np.arange(4), j.shape))
            by = np.argsort(verts, kind="stable")
            first = w[by][np.searchsorted(verts[by], verts[by])]
            assert np.abs(w[by] - first).max() < 1e-9
    assert outside > 0  # some corners did extrapolate


def test_skin_influences_stay_one_per_vertex_with_more_joints_than_four():
    """Eight joints, each vertex with its four strongest: interpolating top-4 influences from different roots
    (or extrapolating them where a point was dropped) would give one vertex's corners different influences, a
    crack once the torn model animates (0.1 of the weight on this sphere, 0.24 on CesiumMan). Influences are
    kept per vertex: every corner at a vertex carries the same ones, an input vertex keeps the input's exactly,
    and a new vertex has those interpolated, with the record's coordinates, at its first written corner."""
    from lacero_server.mesh.tissue import interpolate_skin_reference

    pos, faces = icosphere(3, 0.05)
    u = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) / math.sqrt(3.0)
    raw = np.exp(4.0 * u @ cube.T)
    top = np.argsort(-raw, axis=1)[:, :4]
    vw = np.take_along_axis(raw, top, axis=1)
    vw /= vw.sum(axis=1, keepdims=True)
    for seed in range(100, 103):
        for width in (0.0, 0.002):
            rng = np.random.default_rng(seed)
            mesh = TissueMesh(pos, faces, {"joints": top[faces].astype(np.int64), "weights": vw[faces]})
            engine = TearEngine(mesh, width=width)
            lo, hi = pos.min(0), pos.max(0)
            for _ in range(6):
                a, b = lo + (hi - lo) * rng.uniform(0.2, 0.8, 3), lo + (hi - lo) * rng.uniform(0.2, 0.8, 3)
                axis = rng.normal(size=3)
                axis /= np.linalg.norm(axis)
                for pnt in line(a, b, 0.002):
                    tip = np.asarray(pnt) - 0.05 * axis
                    j0, w0 = mesh.corner_attr["joints"].copy(), mesh.corner_attr["weights"].copy()
                    rec = engine.step(BladeSample(tip, tip + 0.1 * axis, True)).record
                    if not len(rec.vertex_ids):
                        continue
                    want_j, want_w = interpolate_skin_reference(j0[rec.face_root], w0[rec.face_root], rec.face_bary)
                    got_j, got_w = mesh.corner_attr["joints"][rec.face_ids], mesh.corner_attr["weights"][rec.face_ids]
                    for v in rec.vertex_ids:
                        f, c = np.argwhere(rec.face_vert == v)[0]  # its first written corner
                        np.testing.assert_array_equal(got_j[f, c], want_j[f, c])
                        np.testing.assert_allclose(got_w[f, c], want_w[f, c], rtol=0, atol=1e-15)
                engine.end_stroke()
            alive = mesh.alive_faces()
            verts = mesh.face_vert[alive].ravel()
            j = mesh.corner_attr["joints"][alive].reshape(-1, 4)
            w = mesh.corner_attr["weights"][alive].reshape(-1, 4)
            by = np.argsort(verts, kind="stable")
            first = by[np.searchsorted(verts[by], verts)]  # the first corner listed at each corner's vertex
            assert np.array_equal(j, j[first]) and np.array_equal(w, w[first])
            inp = verts < len(pos)
            assert inp.sum() < len(verts)  # it tore
            assert np.array_equal(j[inp], top[verts[inp]]) and np.array_equal(w[inp], vw[verts[inp]])


def assert_new_vertices_first_written_inside(results):
    """Each vertex a step made, with a face written whose root it lies inside, is first written in such a face:
    its attributes, skin influences and particles come from its first written corner. Before the record was
    ordered so, a cap flipped across a root edge left one vertex first written 0.16 outside (creased box, seed
    103, width 0.002, step 37)."""
    for i, r in enumerate(results):
        rec = r.record
        for v in rec.vertex_ids:
            rows, corners = np.nonzero(rec.face_vert == v)
            out = -rec.face_bary[rows, corners].min(axis=1)
            assert out[0] <= 1e-9 or (out > 1e-9).all(), f"step {i}: vertex {v} first written {out[0]:.3g} outside"


def shreds_afloat(mesh, results, faces_in, snap) -> int:
    """Faces afloat (no edge shared) beyond the input's, less the fragments a width-0 cut freed: a fragment has a
    corner more than two snaps off the plane of the step that wrote it (the cut went through its old face). A
    face lying in that plane, cut on every side by snapping, is a shred and counts."""
    p, f = live(mesh)
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, inverse, count = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    alive = np.flatnonzero(mesh.face_alive[: mesh.face_high])
    isolated = set(alive[(count[inverse.reshape(-1, 3)] == 1).all(axis=1)].tolist())
    n = len(isolated) - isolated_face_count(faces_in)
    for r in reversed(results):  # the last step that wrote a slot wrote the face there now
        for fid in r.record.face_ids.tolist():
            if fid in isolated:
                isolated.discard(fid)
                plane = r.plane
                if np.abs(mesh.vertex_pos[mesh.face_vert[fid]] @ plane[:3] - plane[3]).max() > 2.0 * snap:
                    n -= 1
    return n


@pytest.mark.parametrize("width", [0.0, 0.002])
def test_random_strokes_over_many_seeds_keep_every_invariant(width):
    """Six random strokes on each generated mesh, over eight seeds. No new face under 1 degree either: before
    rungs, apexes and the 3-degree cap splits of destructive steps, the seeds left 8 on the sphere, 19 on the
    creased box and 4 on the thin plate at width 0.002 (1, 1, 2 at width 0). All are listed when one is back.
    No face is left afloat either. Before shreds were removed with the gap, the thin plate kept one in a 2 mm
    gap (seed 104). At width 0, a face whose corners all snapped onto the cut was cut off on every side (seed
    105), before such a face was kept attached across one edge. A cut can free a true fragment, a face it
    crosses that hung by the one edge the cut severs (the thin plate with seed 105 at width 0, since points on
    straight lips are dropped), or one crossing strokes cut out (three on the thin plate with seed 259): these
    are told apart by a corner off the cut's plane."""
    left = {}
    afloat = {}
    for seed in range(100, 108):
        rng = np.random.default_rng(seed)
        for name, mesh_fn in RANDOM_MESHES.items():
            results = []
            mesh, engine, pos, faces = random_strokes(mesh_fn, rng, width, results=results)
            assert_valid(mesh, pos, faces, new_slivers=len(faces))  # every sliver is listed below
            if width == 0.0:
                assert_original_vertices_unmoved(mesh, pos)
                n = shreds_afloat(mesh, results, faces, engine.tol.snap_cap)
            else:
                n = isolated_face_count(live(mesh)[1]) - isolated_face_count(faces)
            if n > 0:
                afloat[(name, seed)] = n
            assert engine.defects == 0
            assert_new_vertices_first_written_inside(results)
            if (n := new_slivers(mesh, pos, faces)) > 0:
                left[(name, seed)] = n
    assert not left, f"new faces under 1 degree: {left}"
    assert not afloat, f"faces afloat: {afloat}"


@pytest.mark.parametrize("name", ["bunny_3365.obj", "spot.obj"])
def test_random_strokes_on_the_shared_models_tear_every_chord(name):
    """Six random strokes in 2 mm steps on a shared model, with a 2 mm gap, over nine seeds. Every chord is
    cut: a chord's ends snap onto vertices up to a snap off the piece's plane, and the walk between them used
    to follow that plane, found no edge ahead of an end lying off it and gave up (1, 1, 1 and 3 such defects
    on the bunny with seeds 0, 4, 5 and 6). It now walks the plane through both ends. No face is left afloat:
    on the bunny with seed 8, a long thin face kept beside the gap lost both neighbours and had the tissue's
    boundary on its third side, beyond the faces plan_step keeps; it is a shred now that such an edge is
    checked among all the faces queried. Each new vertex is first written inside its root. No new face under 1
    degree is left: 1 was on the bunny over these seeds (and 4 on spot), before a step that would leave one
    was planned again with finer snaps (9 and 11 before earlier passes)."""
    tm = trimesh.load(shared_model(name), process=False)
    pos, faces = np.asarray(tm.vertices, float), np.asarray(tm.faces)
    for seed in range(9):
        results = []
        mesh, engine, _, _ = random_strokes(lambda: (pos, faces), np.random.default_rng(seed), 0.002, results=results)
        assert engine.defects == 0, f"seed {seed}"
        assert_new_vertices_first_written_inside(results)
        assert_valid(mesh, pos, faces)
        assert isolated_face_count(live(mesh)[1]) <= isolated_face_count(faces), f"seed {seed}: a face afloat"


@pytest.mark.parametrize("seed", [102, 124])
def test_a_step_whose_chord_walk_gives_up_is_planned_again_with_finer_snaps(seed):
    """Random strokes on the shared bunny with a 2 mm gap (seeds 102 and 124): one step's plan with the mesh's
    snaps leaves part of a chord uncut (a defect); planned again with finer snaps (0.7 and 0.5 of them), it has
    none. Without the second plan (an engine with no finer snaps to try) the defect stays."""
    tm = trimesh.load(shared_model("bunny_3365.obj"), process=False)
    pos, faces = np.asarray(tm.vertices, float), np.asarray(tm.faces)
    engine, without = strokes_with_finer_snaps_or_not(lambda: (pos, faces), seed, 0.002)
    assert engine.defects == 0 and engine.replanned >= 1
    assert without.defects == 1
    assert_valid(engine.mesh, pos, faces)


def centroids_inside_gaps(mesh, results, width, margin) -> int:
    """Live faces whose centroid lies deeper than ``margin`` inside a step's gap: within width/2 - margin of its
    swept plane and more than margin inside its swept quad (the gap as the issue defines it)."""
    p, f = live(mesh)
    cen = p[f].mean(axis=1)
    bad = set()
    for r in results:
        if r.quad is None:
            continue
        n, d, q = r.plane[:3], r.plane[3], r.quad
        dist = cen @ n - d
        cand = np.flatnonzero(np.abs(dist) < width / 2 - margin)
        pts = cen[cand] - dist[cand, None] * n
        turn = np.dot(np.cross(q[1] - q[0], q[2] - q[0]) + np.cross(q[2] - q[0], q[3] - q[0]), n)
        inside = np.ones(len(cand), bool)
        for i in range(4):
            e = q[(i + 1) % 4] - q[i]
            if np.linalg.norm(e) > 0:
                inward = np.sign(turn) * np.cross(n, e) / np.linalg.norm(e)
                inside &= (pts - q[i]) @ inward > margin
        bad.update(cand[inside].tolist())
    return len(bad)


def test_a_gap_whose_sides_are_the_tissues_surfaces_removes_them_whole():
    """A 2 mm gap cut along the middle of the 2 mm thin plate, the blade lying flat: the slab's two sides are
    the plate's top and bottom. The faces there lie in the box's sides, so their centroids are on its boundary:
    judged by the centroid alone, rounding kept some and dropped others, leaving faces afloat in the hole (up
    to 304 after six random strokes). All of them go, and the hole's rim is the box's tip, end and cap sides."""
    pos, faces = thin_sheet()
    samples = [BladeSample(np.array([x, -0.015, -0.001]), np.array([x, 0.015, -0.001]), True)
               for x, _ in line((-0.02, 0.0), (0.02, 0.0), 0.002)]
    mesh, engine, _ = tear(pos, faces, samples, width=0.002)
    p, f = assert_valid(mesh, pos, faces)
    assert engine.defects == 0
    tol = engine.tol.snap_cap
    cen = p[f].mean(axis=1)
    inside = (np.abs(cen[:, 0]) < 0.02 - tol) & (np.abs(cen[:, 1]) < 0.015 - tol)
    assert not inside.any(), f"{inside.sum()} faces left in the hole"
    uniq, count = edge_counts(f)
    single = {tuple(e) for e in uniq[count == 1]}
    afloat = [k for k, t in enumerate(f) if all(tuple(sorted((t[i], t[(i + 1) % 3]))) in single for i in range(3))]
    assert not afloat, f"{len(afloat)} faces afloat"
    # the hole goes through: 4 cm x 3 cm gone from each of the two surfaces
    area = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
    n_z = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])[:, 2]
    flat = np.abs(n_z) > 0.999 * 2 * area
    assert area[flat].sum() == pytest.approx(2 * (0.1 * 0.06 - 0.04 * 0.03), rel=1e-9)


def test_random_destructive_strokes_leave_no_face_inside_a_gap():
    # A snap moves a point by at most a snap cap, so a face's centroid may sit inside the gap by a third of that;
    # one snap cap deep is inside for sure.
    w, found = 0.002, {}
    for seed in range(100, 108):
        rng = np.random.default_rng(seed)
        for name, mesh_fn in RANDOM_MESHES.items():
            results = []
            mesh, engine, _, _ = random_strokes(mesh_fn, rng, w, results=results)
            if n := centroids_inside_gaps(mesh, results, w, engine.tol.snap_cap):
                found[(name, seed)] = n
    assert not found, f"faces inside a gap: {found}"


# -- width > 0 -------------------------------------------------------------------------------------------------


def test_destructive_tear_removes_the_gap_and_leaves_a_clean_edge():
    pos, faces = slab()
    w = 0.003
    s = vertical_stroke(line((-0.03, 0.0), (0.03, 0.0), 0.002), -0.004, 0.02)
    mesh, engine, _ = tear(pos, faces, s, width=w)
    p, f = assert_valid(mesh, pos, faces)
    cen = p[f].mean(axis=1)
    top = np.abs(cen[:, 2]) < 1e-9
    inside = top & (np.abs(cen[:, 1]) < w / 2) & (np.abs(cen[:, 0]) < 0.03)
    assert not inside.any(), "a face inside the gap survived"
    b = lips(mesh, faces)
    # the hole's edge: the two long sides at y = +-w/2 and the end caps at x = +-0.03
    on_side = np.abs(np.abs(p[b, 1]) - w / 2) <= engine.tol.snap_cap
    on_cap = np.abs(np.abs(p[b, 0]) - 0.03) <= engine.tol.snap_cap
    assert (on_side | on_cap).all(), "the edge of the gap is jagged"
    assert trimesh.Trimesh(p, f, process=False).euler_number == 1


def test_destructive_curved_tear_is_mitred_without_jags():
    pos, faces = slab()
    w = 0.002
    path = curved_path(46)
    mesh, engine, _ = tear(pos, faces, vertical_stroke(path, -0.004, 0.02), width=w)
    p, f = assert_valid(mesh, pos, faces)
    b = lips(mesh, faces)
    # every edge vertex of the hole is w/2 from the stroke's polyline (no overlaps, no wedges), or on a cap
    poly = np.array(path)
    d = distance_to_polyline(p[b, :2], poly)
    cap = (np.linalg.norm(p[b, :2] - poly[0], axis=1) <= w / 2 + 1e-4) | \
          (np.linalg.norm(p[b, :2] - poly[-1], axis=1) <= w / 2 + 1e-4)
    err = np.abs(d[~cap] - w / 2)
    # chord error of a polyline approximating the offset curve at the mitre is tiny at 2 mm steps
    assert err.max() <= 1.5e-4, f"edge deviates {err.max():.2e} m from the w/2 offset"
    assert trimesh.Trimesh(p, f, process=False).euler_number == 1


def test_destructive_tear_with_the_tip_inside_the_tissue_clips_the_notch_along_the_tip_path():
    # A blade whose tip runs 6 mm deep inside the 15 mm slab, out through the side wall at x = 0.06: the wall
    # gets a notch down to the tip's path, clipped there as straight as along the gap's sides.
    pos, faces = slab()
    w, y0, z_tip = 0.002, 0.0003, -0.006
    mesh, engine, _ = tear(pos, faces, vertical_stroke(line((0.04, y0), (0.07, y0), 0.002), z_tip, 0.02), width=w)
    p, f = assert_valid(mesh, pos, faces)
    tol = engine.tol.snap_cap
    cen = p[f].mean(axis=1)
    t = p[f]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    strip = np.abs(cen[:, 1] - y0) < w / 2
    top = np.abs(cen[:, 2]) < 1e-12
    wall = np.abs(cen[:, 0] - 0.06) < 1e-12
    assert not (top & strip & (cen[:, 0] > 0.04)).any(), "a face inside the gap survived on the top"
    assert not (wall & strip & (cen[:, 2] > z_tip)).any(), "a face inside the notch survived on the wall"
    # the wall lost exactly the notch: w wide, down to the tip's path
    assert area[wall].sum() == pytest.approx(0.08 * 0.015 - w * -z_tip, rel=1e-9)
    b = lips(mesh, faces)
    on_wall = np.abs(p[b, 0] - 0.06) < 1e-12
    on_side = np.abs(np.abs(p[b, 1] - y0) - w / 2) <= tol
    on_tip_path = np.abs(p[b, 2] - z_tip) <= tol
    assert on_wall.any() and (on_side | on_tip_path)[on_wall].all(), "the notch's edge is jagged"
    assert trimesh.Trimesh(p, f, process=False).euler_number == 1  # one opening, from the top over the edge


def test_destructive_curved_tear_with_the_tip_inside_the_tissue_clips_the_notch_at_every_mitre():
    # The same as above along a curve (mitred boxes, their wedges' tip sides among the pieces), leaving the slab
    # through its side wall at an angle: the notch's floor is the tip's path, its sides the gap's sides.
    pos, faces = slab()
    w, z_tip = 0.002, -0.006
    path = [(x, 0.004 * math.sin(150.0 * (x - 0.036))) for x in np.arange(0.036, 0.0701, 0.002)]
    mesh, engine, _ = tear(pos, faces, vertical_stroke(path, z_tip, 0.02), width=w)
    p, f = assert_valid(mesh, pos, faces)
    tol = engine.tol.snap_cap
    poly = np.array(path)
    cen = p[f].mean(axis=1)
    wall = np.abs(cen[:, 0] - 0.06) < 1e-12
    inside = (distance_to_polyline(cen[:, :2], poly) < w / 2 - tol) & (cen[:, 2] > z_tip + tol)
    assert not (wall & inside).any(), "a face inside the notch survived on the wall"
    b = lips(mesh, faces)
    on_wall = np.abs(p[b, 0] - 0.06) < 1e-12
    on_side = np.abs(distance_to_polyline(p[b, :2], poly) - w / 2) <= tol
    on_tip_path = np.abs(p[b, 2] - z_tip) <= tol
    assert on_wall.sum() >= 4 and (on_side | on_tip_path)[on_wall].all(), "the notch's edge is jagged"
    assert (p[b[on_wall], 2] >= z_tip - tol).all(), "the notch goes deeper than the tip"
    assert trimesh.Trimesh(p, f, process=False).euler_number == 1

# -- attributes ------------------------------------------------------------------------------------------------


def test_new_vertices_interpolate_attributes_like_their_positions():
    pos, faces = slab()
    # an attribute that is a linear function of position is reproduced exactly by the interpolation
    uv = pos[faces][:, :, :2] * 10.0 + 0.5
    normal = np.zeros(faces.shape + (3,))
    normal[..., 2] = 1.0
    mesh, _, _ = tear(pos, faces, vertical_stroke(curved_path(), -0.004, 0.02),
                      corner_attr={"uv": uv, "normal": normal})
    faces_live = mesh.alive_faces()
    corner_pos = mesh.vertex_pos[mesh.face_vert[faces_live]]
    assert np.allclose(mesh.corner_attr["uv"][faces_live], corner_pos[:, :, :2] * 10.0 + 0.5, atol=1e-12)
    n = mesh.corner_attr["normal"][faces_live]
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0)


@pytest.mark.parametrize("which", ["kernel", "reference"])
def test_skin_weights_keep_four_largest_and_sum_to_one(which):
    from lacero_server.mesh.tissue import interpolate_skin, interpolate_skin_reference
    _interpolate_skin = interpolate_skin if which == "kernel" else interpolate_skin_reference
    rng = np.random.default_rng(3)
    m = 50
    joints = rng.integers(0, 8, size=(m, 3, 4))
    weights = rng.random((m, 3, 4))
    weights /= weights.sum(-1, keepdims=True)
    bary = rng.random((m, 3, 3))
    bary /= bary.sum(-1, keepdims=True)
    j_out, w_out = _interpolate_skin(joints, weights, bary)
    assert np.allclose(w_out.sum(-1), 1.0)
    for f in range(m):
        for c in range(3):
            acc = {}
            for r in range(3):
                for k in range(4):
                    acc[int(joints[f, r, k])] = acc.get(int(joints[f, r, k]), 0.0) + bary[f, c, r] * weights[f, r, k]
            top = sorted(acc.items(), key=lambda kv: -kv[1])[:4]
            total = sum(v for _, v in top)
            expect = {j: v / total for j, v in top if v > 0}
            got = {int(j): float(v) for j, v in zip(j_out[f, c], w_out[f, c]) if v > 0}
            assert got.keys() == expect.keys()
            for j in got:
                assert got[j] == pytest.approx(expect[j])


def test_tear_is_deterministic():
    pos, faces = slab()
    s = vertical_stroke(curved_path(), -0.004, 0.02)
    a, _, ra = tear(pos, faces, s, width=0.002)
    b, _, rb = tear(pos, faces, s, width=0.002)
    assert np.array_equal(a.vertex_pos[: a.vertex_count], b.vertex_pos[: b.vertex_count])
    assert np.array_equal(a.face_vert, b.face_vert) and np.array_equal(a.face_alive, b.face_alive)
    for x, y in zip(ra, rb):
        assert np.array_equal(x.face_ids, y.face_ids) and np.array_equal(x.face_vert, y.face_vert)


def test_change_records_rebuild_the_mesh_on_a_mirror():
    """Applying the records to a copy of the input (as a client mirror does) gives the server's mesh."""
    from lacero_protocol.change import apply_topology
    pos, faces = slab()
    mesh, _, records = tear(pos, faces, vertical_stroke(curved_path(), -0.004, 0.02), width=0.002)
    vp = np.zeros((mesh.vertex_capacity, 3))
    vp[: len(pos)] = pos
    fv = np.zeros((mesh.face_capacity, 3), np.int32)
    fv[: len(faces)] = faces
    fa = np.zeros(mesh.face_capacity, bool)
    fa[: len(faces)] = True
    for r in records:
        apply_topology(r, vp, fv, fa)
    assert np.array_equal(fa, mesh.face_alive)
    assert np.array_equal(fv[fa], mesh.face_vert[mesh.face_alive])
    used = np.unique(fv[fa])
    assert np.array_equal(vp[used], mesh.vertex_pos[used])


def test_retriangulation_stays_within_the_touched_faces():
    pos, faces = slab()
    path = line((-0.02, 0.0), (0.02, 0.0), 0.002)
    mesh, engine, records = tear(pos, faces, vertical_stroke(path, -0.004, 0.02))
    removed = np.unique(np.concatenate([r.face_removed for r in records]))
    removed = removed[removed < len(faces)]
    c = pos[faces[removed]]
    margin = 2 * engine.tol.snap_cap + 0.001
    # every input face that changed touches the swept region's bounding box
    assert (c[:, :, 0].max(1) >= -0.02 - margin).all() and (c[:, :, 0].min(1) <= 0.02 + margin).all()
    assert ((c[:, :, 1].min(1) <= margin) & (c[:, :, 1].max(1) >= -margin)).all()
    assert (c[:, :, 2].max(1) >= -0.004 - margin).all()


# -- the shared models -------------------------------------------------------------------------------------------


def shared_stroke(name, x_frac):
    tm = trimesh.load(shared_model(name), process=False)
    pos, faces = np.asarray(tm.vertices), np.asarray(tm.faces)
    lo, hi = pos.min(0), pos.max(0)
    c = (lo + hi) / 2
    ext = (hi - lo).max()
    # a vertical blade from the middle upward, swept side to side across the top half
    path = [(c[0] + x_frac * ext + 0.02 * ext * math.sin(20 * z / ext), z)
            for z in np.arange(c[2] - 0.15 * ext, c[2] + 0.15 * ext, 0.0027 * ext)]
    samples = []
    for x, z in path:
        tip = np.array([x, c[1], z])
        samples.append(BladeSample(tip, tip + np.array([0, ext, 0]), True))
    return pos, faces, samples


SHARED = [("bunny_3365.obj", -0.27), ("bunny_3365_closed.obj", -0.27), ("spot.obj", 0.0)]


def test_no_new_slivers_where_snapping_cannot_reach():
    """The bunny's edges reach 86 mm, 127x the snap cap: crossings just beyond the cap from a vertex or an edge
    leave polygons no triangulation of their vertices keeps above 1 degree; Steiner points mend them."""
    pos, faces, samples = shared_stroke("bunny_3365.obj", -0.27)
    mesh, _, _ = tear(pos, faces, samples)
    assert_valid(mesh, pos, faces)


@pytest.mark.parametrize("name,x_frac", SHARED)
@pytest.mark.parametrize("width", [0.0, 0.004])
def test_shared_models_tear_cleanly(name, x_frac, width):
    pos, faces, samples = shared_stroke(name, x_frac)
    # the input's corner positions as an attribute: interpolated with the faces' barycentric coordinates, they
    # must give the corners' positions back (Steiner points included, and the corners of faces rewired where a
    # point was dropped off a straight lip, which may lie outside their root, corners the step made too), and a
    # vertex the step made is first written in a face whose root it lies in: its coordinates there are in [0, 1]
    mesh, engine, records = tear(pos, faces, samples, width=width, corner_attr={"xyz": pos[faces]})
    live_faces = mesh.alive_faces()
    assert np.allclose(mesh.corner_attr["xyz"][live_faces], mesh.vertex_pos[mesh.face_vert[live_faces]],
                       rtol=0, atol=1e-12 * engine.tol.extent)
    for i, r in enumerate(records):
        for v in r.vertex_ids:
            rows, corners = np.nonzero(r.face_vert == v)
            first = r.face_bary[rows[0], corners[0]]
            assert first.min() >= -1e-12 and first.max() <= 1 + 1e-12, f"step {i}: vertex {v} first at {first}"
    # At width 0.004 a face under 1 degree was left on either bunny until caps were split (see kernels.py): it
    # is cut from a face of 2 degrees an earlier step left beside the gap, a few snap caps from that face's long
    # edge, too narrow there for a point inside it to help.
    assert_valid(mesh, pos, faces)
    assert engine.defects == 0
    assert mesh.face_count != len(faces) or width == 0.0
    assert boundary_edge_count(live(mesh)[1]) > boundary_edge_count(faces)


def test_opening_pushes_the_lips_apart_with_a_taper_and_only_when_lips_were_kept():
    pos, faces = slab()
    path = line((-0.03, 0.001), (0.03, 0.001), 0.002)
    mesh = TissueMesh(pos, faces)
    engine = TearEngine(mesh, record_lips=True)
    for s in vertical_stroke(path, -0.004, 0.02):
        engine.step(s)
    slots, dirs, _, u = engine.lips()
    before = mesh.vertex_pos[slots].copy()
    engine.open(0.001)
    moved = mesh.vertex_pos[slots] - before
    # each lip moves across the cut (along +-y here), by at most 1 mm, most in the middle, ~0 at the ends
    assert np.allclose(moved[:, [0, 2]], 0.0)
    assert np.abs(moved[:, 1]).max() == pytest.approx(0.001, rel=0.05)
    mid = np.abs(u - (u.min() + u.max()) / 2) < 0.005
    ends = (u - u.min() < 0.002) | (u.max() - u < 0.002)
    assert np.abs(moved[mid, 1]).min() > 0.0009 and np.abs(moved[ends, 1]).max() < 0.0003
    # the two lips move in opposite directions, each away from the other: toward its own faces
    assert set(np.sign(moved[mid, 1]).astype(int)) == {-1, 1}
    fv = mesh.face_vert[mesh.alive_faces()]
    cen_y = mesh.vertex_pos[fv].mean(axis=1)[:, 1]
    for k in np.flatnonzero(mid):
        side = np.sign(cen_y[(fv == slots[k]).any(axis=1)].mean() - 0.001)
        assert np.sign(moved[k, 1]) == side
    server_like = TearEngine(TissueMesh(pos, faces))  # keeps no lips, so long sessions do not grow
    with pytest.raises(ValueError, match="record_lips"):
        server_like.open(0.001)


@pytest.mark.parametrize("unit", [False, True])
def test_corner_attribute_kernel_matches_its_reference(unit):
    from lacero_server.mesh.tissue import corner_kernel, interpolate_linear_reference
    rng = np.random.default_rng(5)
    arr = rng.normal(size=(60, 3, 3))
    root = rng.integers(0, 60, 45)
    bary = rng.random((45, 3, 3))
    bary /= bary.sum(-1, keepdims=True)
    out = np.empty((45, 3, 3))
    corner_kernel(arr, root, bary, unit, out)
    np.testing.assert_allclose(out, interpolate_linear_reference(arr, root, bary, unit), atol=1e-15)
    if unit:
        np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0)


@pytest.mark.parametrize("width", [0.0, 0.002])
def test_a_mesh_that_grows_while_torn_tears_as_one_with_room_to_spare(width):
    """Tissue arrays with almost no spare capacity grow during the strokes (and the engine's own per-face and
    per-vertex arrays with them): every record and the torn mesh are the same as with room to spare."""
    pos, faces = icosphere(3, 0.05)
    runs = []
    for spare in (0.01, 2.0):
        rng = np.random.default_rng(5)
        mesh = TissueMesh(pos, faces, spare=spare)
        engine = TearEngine(mesh, width=width)
        records = []
        for _ in range(4):
            a, b = rng.uniform(-0.03, 0.03, 3), rng.uniform(-0.03, 0.03, 3)
            for pnt in line(a, b, 0.002):
                tip = np.asarray(pnt) - np.array([0.0, 0.06, 0.0])
                records.append(engine.step(BladeSample(tip, tip + np.array([0.0, 0.12, 0.0]), True)).record)
            engine.end_stroke()
        runs.append((mesh, records))
    (small, rec_small), (big, rec_big) = runs
    assert small.face_capacity < big.face_capacity and small.face_capacity > int(len(faces) * 1.01)  # it grew
    assert len(rec_small) == len(rec_big)
    for r0, r1 in zip(rec_small, rec_big):
        for name in ("vertex_ids", "vertex_pos", "face_removed", "face_ids", "face_vert", "face_root", "face_bary"):
            assert np.array_equal(getattr(r0, name), getattr(r1, name)), name
    assert sum(len(r.face_ids) for r in rec_small) > 100
    p0, f0 = live(small)
    p1, f1 = live(big)
    assert np.array_equal(p0, p1) and np.array_equal(f0, f1)
    assert_valid(small, pos, faces)
