"""Each fast kernel against a slow, obvious reference written here from the definition."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lacero_server.mesh.default_tissue import slab
from lacero_server.mesh.tissue import TissueMesh
from lacero_server.tear import kernels
from lacero_server.tear.blade import step_pieces
from lacero_server.tear.engine import BladeSample, TearEngine
from lacero_server.tear.grid import FaceGrid
from lacero_server.tear.plan import PLAN_NEW_SLIVERS, PLAN_SLIVERS, plan_slivers
from meshcheck import creased, edge_counts, icosphere, line, live, sheet, triangle_min_angles_deg, triangle_slivers


def test_grid_query_matches_brute_force_box_overlap():
    rng = np.random.default_rng(1)
    pos, faces = icosphere(3, 0.05)
    mesh = TissueMesh(pos, faces)
    grid = FaceGrid(mesh.vertex_pos, mesh.face_vert, mesh.face_alive, cell=0.01)
    out = np.empty(len(faces), np.int32)
    tri = pos[faces]
    flo, fhi = tri.min(axis=1), tri.max(axis=1)
    for _ in range(200):
        c = rng.uniform(-0.06, 0.06, 3)
        h = rng.uniform(0.0, 0.02, 3)
        lo, hi = c - h, c + h
        if rng.random() < 0.3:  # a blade reaching far past the tissue on one axis (the cells there are skipped)
            axis = rng.integers(3)
            lo[axis], hi[axis] = (-1e9, hi[axis]) if rng.random() < 0.5 else (lo[axis], 1e30)
        n = grid.query(mesh.vertex_pos, mesh.face_vert, mesh.face_alive, lo, hi, out)
        expect = np.flatnonzero(np.all(fhi >= lo, axis=1) & np.all(flo <= hi, axis=1))
        assert sorted(out[:n].tolist()) == expect.tolist()


def test_grid_finds_faces_entered_beyond_its_first_extent():
    """Faces inserted after the build, outside every cell the build used, are found; an empty grid finds
    nothing."""
    pos, faces = icosphere(2, 0.05)
    far = pos + np.array([0.3, -0.2, 0.1])  # a second sphere, well away from the first
    mesh = TissueMesh(np.vstack([pos, far]), np.vstack([faces, faces + len(pos)]))
    alive = mesh.face_alive.copy()
    mesh.face_alive[len(faces):] = False
    grid = FaceGrid(mesh.vertex_pos, mesh.face_vert, mesh.face_alive, cell=0.01)
    mesh.face_alive[:] = alive
    grid.insert(mesh.vertex_pos, mesh.face_vert, mesh.face_alive, np.arange(len(faces), 2 * len(faces), dtype=np.int32))
    out = np.empty(2 * len(faces), np.int32)
    n = grid.query(mesh.vertex_pos, mesh.face_vert, mesh.face_alive, np.full(3, -1.0), np.full(3, 1.0), out)
    assert sorted(out[:n].tolist()) == list(range(2 * len(faces)))
    n = grid.query(mesh.vertex_pos, mesh.face_vert, mesh.face_alive, far.min(axis=0), far.max(axis=0), out)
    assert sorted(out[:n].tolist()) == list(range(len(faces), 2 * len(faces)))
    mesh.face_alive[:] = False
    empty = FaceGrid(mesh.vertex_pos, mesh.face_vert, mesh.face_alive, cell=0.01)
    assert empty.query(mesh.vertex_pos, mesh.face_vert, mesh.face_alive, np.full(3, -1.0), np.full(3, 1.0), out) == 0


class ChainedEngine(TearEngine):
    """An engine that checks each step's fused plan (plan_tear) against the three kernels it chains, called one
    by one as the engine called them before: step_pieces, FaceGrid.query, plan_step; and the faces under 1 degree
    it counts (plan_slivers) against :func:`reference_plan_slivers`."""

    planned = 0

    def _plan(self, prev, sample, stroke, tol=None):
        m, tol = self.mesh, tol or self.tol
        pieces = step_pieces(prev.tip, prev.end, sample.tip, sample.end, self.width, stroke.box_end, tol.motion,
                             self.margin)
        if pieces is not None:
            cand = np.empty(m.face_capacity, np.int32)
            cand = cand[: self.grid.query(m.vertex_pos, m.face_vert, m.face_alive, pieces.lo, pieces.hi, cand,
                                          self.grid_slack)]
            need = 64
            while need < 8 * len(cand) + 64:
                need *= 2
            counts = np.zeros(kernels.N_COUNTS, np.int64)
            while len(cand):
                out = (np.empty((need, 3)), np.empty((4 * need, 3), np.int64), np.empty(4 * need, np.int64),
                       np.empty((4 * need, 3, 3)), np.empty(4 * need, np.int64), np.empty(2 * need, np.int64),
                       np.empty((2 * need, 3)))
                kernels.plan_step(m.vertex_pos, m.face_vert, cand, pieces.planes, pieces.cons, pieces.ncons,
                                  pieces.boxes, pieces.box_cons, pieces.nbox_cons, len(pieces.boxes), pieces.lo,
                                  pieces.hi, tol.snap_base, tol.snap_rel, tol.snap_cap, tol.plane,
                                  np.full(m.vertex_capacity, -1, np.int32), self._origin, self._first_new,
                                  self._bary_out, *out, counts)
                if counts[kernels.STATUS] == kernels.OK:
                    break
                need *= 2
        planned = super()._plan(prev, sample, stroke, tol)
        assert planned == (pieces is not None)
        if not planned:
            return planned
        b = self._pieces
        for name in ("planes", "cons", "ncons", "boxes", "box_cons", "nbox_cons"):
            ref = getattr(pieces, name)
            assert np.array_equal(getattr(b, name)[: len(ref)], ref), name
        for name in ("lo", "hi", "normal", "motion"):
            assert np.array_equal(getattr(b, name), getattr(pieces, name)), name
        if self.width > 0:
            for name in ("plane", "tip_con", "end_con", "cap_con", "corners"):
                assert np.array_equal(getattr(stroke.spare, name), getattr(pieces.box_end, name)), name
        if not len(cand):
            assert not self._counts.any()
            return planned
        assert self._counts.tolist() == counts.tolist()
        nnew, nout, nrem, nlip = counts[:4]
        mine = (self._out_vpos[:nnew], self._out_fvert[:nout], self._out_froot[:nout], self._out_fbary[:nout],
                self._out_removed[:nrem], self._out_lip_v[:nlip], self._out_lip_dir[:nlip])
        ref = (out[0][:nnew], out[1][:nout], out[2][:nout], out[3][:nout], out[4][:nrem], out[5][:nlip],
               out[6][:nlip])
        for a, r in zip(mine, ref):
            assert np.array_equal(a, r)
        assert (self._info[PLAN_SLIVERS], self._info[PLAN_NEW_SLIVERS]) == reference_plan_slivers(
            m.vertex_pos, m.face_vert, *ref[:3], ref[4])
        self.planned += 1
        return planned


def reference_plan_slivers(vertex_pos, face_vert, out_vpos, out_fvert, out_froot, removed) -> tuple:
    """plan_slivers in numpy: faces under 1 degree written (corners v >= 0 are slots, v < 0 the plan's new vertex
    -v - 1), less those removed; and the written ones whose root (a face of the mesh) is no such face."""
    out_fvert = np.asarray(out_fvert)
    corners = np.where((out_fvert >= 0)[..., None], vertex_pos[np.maximum(out_fvert, 0)],
                       out_vpos[np.maximum(-out_fvert - 1, 0)]) if len(out_fvert) else np.zeros((0, 3, 3))
    thin = triangle_min_angles_deg(corners) < 1.0
    fresh = int((thin & (triangle_min_angles_deg(vertex_pos[face_vert[np.asarray(out_froot, int)]]) >= 1.0)).sum())
    return int(thin.sum()) - triangle_slivers(vertex_pos[face_vert[removed]]), fresh


def test_plan_slivers_matches_its_reference():
    """Written faces with new and old corners, slivers (a cap, a needle, a face of zero area) among them, and
    removed faces, slivers among those too, and roots sliver or not: the kernel counts what the reference does,
    on random such plans."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        vertex_pos = rng.normal(size=(12, 3))
        out_vpos = rng.normal(size=(6, 3))
        vertex_pos[1] = vertex_pos[0] + 1e-3 * rng.normal(size=3)  # a needle's short edge
        vertex_pos[2] = 0.5 * (vertex_pos[3] + vertex_pos[4]) + 1e-3 * rng.normal(size=3)  # a cap's apex
        out_vpos[0] = vertex_pos[5]  # a face with this corner and vertex 5 has zero area
        face_vert = rng.integers(0, 12, size=(10, 3)).astype(np.int32)
        face_vert[:3] = [[0, 1, 6], [3, 4, 2], [7, 8, 9]]
        out_fvert = np.concatenate([rng.integers(-6, 12, size=(8, 3)), [[0, 1, -2], [2, 3, 4], [5, -1, 7]]])
        out_froot = rng.integers(0, 10, size=len(out_fvert))  # roots: faces 0 and 1 are slivers
        removed = rng.choice(10, size=int(rng.integers(0, 6)), replace=False)
        got = plan_slivers(vertex_pos, face_vert, out_vpos, out_fvert, out_froot, len(out_fvert), removed,
                           len(removed))
        assert got == reference_plan_slivers(vertex_pos, face_vert, out_vpos, out_fvert, out_froot, removed)
    # the reference counts what the contract counts: 3 slivers written, the 1 of face 0 removed; of the 3, the
    # one cut from face 2 is a new one
    assert reference_plan_slivers(vertex_pos, face_vert, out_vpos, out_fvert[-3:], [0, 1, 2], [0, 2]) == (2, 1)


def strokes_over(engine, pos, rng, strokes=4):
    """Straight strokes in 2 mm steps between random points of the mesh's box, random blade directions; each
    ends with a sample that repeats the last (a blade that did not move)."""
    lo, hi = pos.min(0), pos.max(0)
    length = float((hi - lo).max())
    records = []
    for _ in range(strokes):
        a, b = lo + (hi - lo) * rng.uniform(0.2, 0.8, 3), lo + (hi - lo) * rng.uniform(0.2, 0.8, 3)
        axis = rng.normal(size=3)
        axis *= length / np.linalg.norm(axis)
        pts = line(a, b, 0.002)
        for pnt in pts + pts[-1:]:
            tip = np.asarray(pnt) - 0.5 * axis
            records.append(engine.step(BladeSample(tip, tip + axis, True)).record)
        engine.end_stroke()
    return records


@pytest.mark.parametrize("width", [0.0, 0.003])
def test_the_fused_plan_is_the_three_kernels_it_chains(width):
    planned = 0
    for seed, (pos, faces) in enumerate((icosphere(3, 0.05), creased(), slab())):
        engine = ChainedEngine(TissueMesh(pos, faces), width=width)
        strokes_over(engine, pos, np.random.default_rng(seed))
        planned += engine.planned
    assert planned > 100


def test_a_plan_that_outgrows_its_buffers_is_planned_again_with_room():
    """Candidate and output buffers far too small: each step grows them and plans again, to the same records."""
    for width in (0.0, 0.003):
        pos, faces = creased()
        roomy, tight = TearEngine(TissueMesh(pos, faces), width=width), TearEngine(TissueMesh(pos, faces), width=width)
        tight._cand = np.empty(1, np.int32)
        tight._alloc_out(1)
        a, b = strokes_over(roomy, pos, np.random.default_rng(5)), strokes_over(tight, pos, np.random.default_rng(5))
        assert len(tight._cand) > 1 and tight._out_cap > 1
        assert sum(len(r.face_ids) for r in a) > 100
        for ra, rb in zip(a, b, strict=True):
            for name in ("version", "vertex_ids", "vertex_pos", "face_removed", "face_ids", "face_vert", "face_root",
                         "face_bary"):
                assert np.array_equal(getattr(ra, name), getattr(rb, name)), name


def reference_chords(pos, faces, plane, cons):
    """Pure-Python definition of a width-0 cut: per face, the segment where the plane meets it, clipped to
    the convex region. Returns a list of (p, q) segments."""
    n, d = plane[:3], plane[3]
    segs = []
    for f in faces:
        s = [float(np.dot(n, pos[v]) - d) for v in f]
        pts = []
        for i in range(3):
            a, b = f[i], f[(i + 1) % 3]
            sa, sb = s[i], s[(i + 1) % 3]
            if sa == 0.0:
                pts.append(pos[a])
            elif sa * sb < 0:
                t = sa / (sa - sb)
                pts.append(pos[a] + t * (pos[b] - pos[a]))
        if len(pts) != 2:
            continue
        p, q = pts
        u0, u1 = 0.0, 1.0
        for c in cons:
            fp = float(np.dot(c[:3], p) - c[3])
            fq = float(np.dot(c[:3], q) - c[3])
            if fp > 0 and fq > 0:
                u0, u1 = 1.0, 0.0
                break
            if fp > 0 or fq > 0:
                u = fp / (fp - fq)
                if fp > 0:
                    u0 = max(u0, u)
                else:
                    u1 = min(u1, u)
        if u1 > u0:
            segs.append((p + u0 * (q - p), p + u1 * (q - p)))
    return segs


def point_segment_distance(x, a, b):
    ab = b - a
    t = np.clip(np.dot(x - a, ab) / max(np.dot(ab, ab), 1e-300), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab - x))


def test_one_step_tear_matches_the_reference_cut():
    for pos, faces in (sheet(), slab()):
        tip0 = np.array([-0.031, -0.0113, -0.003])
        tip1 = np.array([0.027, 0.0171, -0.003])
        up = np.array([0.0, 0.0, 0.01])
        mesh = TissueMesh(pos, faces)
        engine = TearEngine(mesh)
        engine.step(BladeSample(tip0, tip0 + up, True))
        engine.step(BladeSample(tip1, tip1 + up, True))
        pieces = step_pieces(tip0, tip0 + up, tip1, tip1 + up, 0.0, None, engine.tol.motion, 0.0)
        segs = reference_chords(pos, faces, pieces.planes[0], pieces.cons[0][: pieces.ncons[0]])
        ref_len = sum(np.linalg.norm(q - p) for p, q in segs)
        assert ref_len > 0.05
        p, f = live(mesh)
        uniq, count = edge_counts(f)
        u_in, c_in = edge_counts(np.asarray(faces))
        border_in = {tuple(e) for e in u_in[c_in == 1]}
        new_border = [e for e in uniq[count == 1] if tuple(e) not in border_in]
        # every new boundary edge lies on the reference cut, and the lips together are twice its length
        tol = engine.tol.snap_cap
        for a, b in new_border:
            mid = 0.5 * (p[a] + p[b])
            assert min(point_segment_distance(mid, s0, s1) for s0, s1 in segs) <= tol
        lip_len = sum(np.linalg.norm(p[a] - p[b]) for a, b in new_border)
        assert abs(lip_len - 2 * ref_len) <= 4 * tol


def test_pieces_kernel_region_is_the_swept_quad():
    tip0, end0 = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.02])
    tip1, end1 = np.array([0.01, 0.002, 0.0]), np.array([0.011, 0.002, 0.02])
    p = step_pieces(tip0, end0, tip1, end1, 0.0, None, 1e-9, 0.0)
    n, d = p.planes[0, :3], p.planes[0, 3]
    assert abs(np.linalg.norm(n) - 1) < 1e-12
    # the first blade lies in the plane exactly; the quad's corners are on or inside the region
    assert abs(n @ tip0 - d) < 1e-15 and abs(n @ end0 - d) < 1e-15
    cons = p.cons[0][: p.ncons[0]]
    for x in (tip0, end0, tip1 - (n @ tip1 - d) * n, end1 - (n @ end1 - d) * n):
        assert (cons[:, :3] @ x - cons[:, 3]).max() <= 1e-12
    # a point beyond the second blade, or below the tip path, is outside
    for x in (np.array([0.02, 0.004, 0.01]), np.array([0.005, 0.001, -0.005])):
        assert (cons[:, :3] @ x - cons[:, 3]).max() > 0



def test_every_destructive_piece_lies_in_a_box_slab():
    """plan_step keeps, for a destructive step, only the faces near a box's slab: every piece (the slab's sides,
    the end caps, the tip and end sides, the mitre wedge's) must lie inside one, checked on points sampled on
    each piece's region along a random wandering stroke."""
    rng = np.random.default_rng(3)
    w = 0.004
    tip, up = np.zeros(3), np.array([0.0, 0.0, 0.03])
    prev, checked = None, 0
    for _ in range(40):
        step = rng.normal(size=3) * [0.002, 0.002, 0.0005]
        tip1, up1 = tip + step, up + rng.normal(size=3) * 0.002
        p = step_pieces(tip, tip + up, tip1, tip1 + up1, w, prev, 1e-9, 0.0)
        if p is None:
            continue
        for k in range(len(p.planes)):
            n, d = p.planes[k, :3], p.planes[k, 3]
            x = rng.uniform(p.lo - 0.01, p.hi + 0.01, (4000, 3))
            x -= (x @ n - d)[:, None] * n
            cons = p.cons[k][: p.ncons[k]]
            x = x[((x @ cons[:, :3].T - cons[:, 3]) <= 0).all(axis=1)]
            slab = np.abs(x @ p.boxes[:, :3].T - p.boxes[:, 3]) <= p.boxes[:, 4] + 1e-12
            assert slab.any(axis=1).all(), f"piece {k} leaves every box's slab"
            checked += len(x)
        tip, up, prev = tip1, up1, p.box_end
    assert checked > 10000

def planar_area(t):
    """Signed area of triangle t (3 x 3) seen from +z."""
    return 0.5 * np.cross(t[1] - t[0], t[2] - t[0])[2]


def planar_local_mesh(xy, roots, tris, cap, changed=(0,), nv=16, nf=16):
    """A local mesh in z = 0 for the quality kernels: vertices ``xy`` (name -> coordinates in snap caps, in
    order), ``roots`` (corner-name triples of the root faces) and ``tris`` ((corner names, root index)), a face
    changed when its root is in ``changed``, every corner's barycentric coordinates those of its position in its
    root.
    Returns (loc, roots' corner positions, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed,
    cnt)."""
    ids = list(xy)
    loc = {g: i for i, g in enumerate(ids)}
    lv_pos = np.zeros((nv, 3))
    for g, (x, y) in xy.items():
        lv_pos[loc[g]] = (x * cap, y * cap, 0.0)
    lv_glob = np.full(nv, -1, np.int64)
    lv_glob[:len(ids)] = np.arange(len(ids))  # all existing vertices
    rpos = [np.array([lv_pos[loc[g]] for g in r]) for r in roots]
    lf_v = np.zeros((nf, 3), np.int64)
    lf_alive = np.zeros(nf, np.bool_)
    lf_root = np.zeros(nf, np.int64)
    lf_tag = np.zeros(nf, np.int64)
    lf_bary = np.zeros((nf, 3, 3))
    lf_changed = np.zeros(nf, np.bool_)

    def bary(p, r):
        m = np.stack([r[1] - r[0], r[2] - r[0]], 1)[:2]
        b12 = np.linalg.solve(m, (p - r[0])[:2])
        return np.array([1 - b12.sum(), b12[0], b12[1]])

    for f, (tri, r) in enumerate(tris):
        lf_v[f] = [loc[g] for g in tri]
        lf_alive[f] = True
        lf_root[f] = lf_tag[f] = r
        lf_changed[f] = r in changed
        lf_bary[f] = [bary(lv_pos[loc[g]], rpos[r]) for g in tri]
    cnt = np.array([len(ids), len(tris)], np.int64)
    return loc, rpos, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt


def assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, fa, roots, area):
    """The faces ``fa`` form a manifold, consistently oriented patch of the given area, every corner where its
    root's barycentric coordinates say."""
    faces = lf_v[fa]
    _, count = edge_counts(faces)
    assert count.max() <= 2
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len(np.unique(directed, axis=0)) == len(directed)
    assert sum(planar_area(lv_pos[f]) for f in faces) == pytest.approx(area, rel=1e-12)
    for f in fa:
        assert planar_area(lv_pos[lf_v[f]]) > 0
        assert lf_bary[f].min() >= -1e-12
        np.testing.assert_allclose(lf_bary[f] @ roots[lf_root[f]], lv_pos[lf_v[f]], atol=1e-15)


# -- Steiner points ----------------------------------------------------------------------------------------------


def reference_min_angle_sine(a, b, c):
    """Sine of the smallest angle of triangle abc, from its three angles."""
    angles = []
    for o, p, q in ((a, b, c), (b, c, a), (c, a, b)):
        u, v = p - o, q - o
        angles.append(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1.0, 1.0)))
    return float(np.sin(min(angles)))


def reference_fan_quality(poly, s):
    """Smallest sine of the smallest angle over the fan (P_i, P_i+1, S), or -1 if a fan face is not counter-clockwise
    (S outside the polygon's kernel)."""
    worst = 1.0
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        if (a[0] - s[0]) * (b[1] - s[1]) - (a[1] - s[1]) * (b[0] - s[0]) <= 0.0:
            return -1.0
        worst = min(worst, reference_min_angle_sine(np.append(a, 0.0), np.append(b, 0.0), np.append(s, 0.0)))
    return worst


def reference_best_steiner(poly, n=400):
    """The best fan's quality by brute force: every point of a fine grid over the polygon's bounding box."""
    lo, hi = poly.min(0), poly.max(0)
    x, y = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    s = np.stack([x.ravel(), y.ravel()], 1)
    worst = np.ones(len(s))
    for i in range(len(poly)):
        a, b = poly[i] - s, poly[(i + 1) % len(poly)] - s  # the fan face (P_i, P_i+1, S) seen from S
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        sides = np.stack([np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1),
                          np.full(len(s), np.linalg.norm(poly[(i + 1) % len(poly)] - poly[i]))], 1)
        # the smallest angle is opposite the shortest side: sine = twice the area * shortest / product of sides
        q = np.where(cross > 0.0, cross * sides.min(1) / np.maximum(sides.prod(1), 1e-300), -1.0)
        worst = np.minimum(worst, q)
    return float(worst.max())


def steiner_polygons():
    """Cavities like the ones a tear leaves: a short side or a vertex near a long side, and a few random convex
    and star-shaped polygons."""
    rng = np.random.default_rng(11)
    out = [np.array([[0.0, 0.0], [1.0, 0.0], [0.6, 0.012]]),                      # a vertex near a long side
           np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.02], [0.97, 0.04], [0.0, 0.03]]),
           np.array([[0.0, 0.0], [0.05, -0.01], [1.0, 0.0], [0.5, 0.4], [0.04, 0.015]])]
    for _ in range(5):
        k = int(rng.integers(3, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        r = rng.uniform(0.4, 1.0, k)
        out.append(np.stack([r * np.cos(ang), r * np.sin(ang)], 1))
    return out


def test_steiner_quality_kernels_match_their_references():
    from lacero_server.tear import kernels
    rng = np.random.default_rng(12)
    for _ in range(200):
        a, b, c = rng.normal(size=(3, 3))
        assert kernels._sin_min_angle(a, b, c) == pytest.approx(reference_min_angle_sine(a, b, c), rel=1e-9)
    for poly in steiner_polygons():
        k = len(poly)
        le = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
        for s in rng.uniform(poly.min(0), poly.max(0), size=(50, 2)):
            q = kernels._fan_quality(poly[:, 0].copy(), poly[:, 1].copy(), le, k, s[0], s[1], -2.0)
            ref = reference_fan_quality(poly, s)
            assert q == pytest.approx(ref, rel=1e-9, abs=1e-12)
            # with a floor (the search's best so far): the same value over it, one at or under it otherwise
            for floor in (-0.5, 0.5 * ref, ref - 1e-9, ref + 1e-9, 0.9):
                q_floor = kernels._fan_quality(poly[:, 0].copy(), poly[:, 1].copy(), le, k, s[0], s[1], floor)
                if q > floor:
                    assert q_floor == q
                else:
                    assert q_floor <= floor


def test_steiner_point_is_as_good_as_a_brute_force_search():
    from lacero_server.tear import kernels
    for poly in steiner_polygons():
        k = len(poly)
        le = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
        scratch = [np.empty(k + 5) for _ in range(4)]
        q, sx, sy = kernels._place_steiner(poly[:, 0].copy(), poly[:, 1].copy(), le, k, *scratch)
        ref = reference_best_steiner(poly)
        # the point is in the kernel, its quality is what it claims, and a grid point does little better: the
        # compass search ends on a step of 1e-3 of the kernel's size, and on a ridge of the max-min (where two
        # fan faces tie) none of its eight directions may climb; measured 0.947 of the grid's best on the third
        # polygon, 0.9997 or better on the others
        assert q == pytest.approx(reference_fan_quality(poly, np.array([sx, sy])), rel=1e-9)
        assert q > 0.0
        assert q >= 0.93 * ref


def test_the_fan_bound_is_never_below_any_fan_nor_far_above_the_best():
    """_fan_bound lets the Steiner search skip cavities that cannot be kept: it must bound every point's fan
    quality (grid of points, and the search's own best) and, on a cavity with a sharp corner, be that corner's
    half angle (where no search is needed)."""
    from lacero_server.tear import kernels
    for poly in steiner_polygons():
        k = len(poly)
        bound = kernels._fan_bound(poly[:, 0].copy(), poly[:, 1].copy(), k)
        assert reference_best_steiner(poly) <= bound * (1 + 1e-12)
        le = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
        q, _, _ = kernels._place_steiner(poly[:, 0].copy(), poly[:, 1].copy(), le, k,
                                         *[np.empty(k + 5) for _ in range(4)])
        assert q <= bound * (1 + 1e-12)
        # the half angle of the sharpest corner: the angle between the sides, reflex where the polygon turns right
        ang = []
        for m in range(k):
            a, b = poly[m - 1] - poly[m], poly[(m + 1) % k] - poly[m]
            t = math.acos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))
            ang.append(t if b[0] * a[1] - b[1] * a[0] >= 0 else 2 * math.pi - t)
        assert bound == pytest.approx(math.sin(min(min(ang) / 2, math.pi / 3)), rel=1e-7)


def reference_cap_params(a, u, v, sd):
    """Where to try the point on edge uv for the cap with widest corner a: the foot of a's perpendicular, then
    at 1, 4 and 16 times a's height (at least sd) either side of it, clamped to sd from the ends, repeats
    dropped."""
    e = v - u
    length = np.linalg.norm(e)
    if length < 2 * sd:
        return []
    foot = (a - u) @ e / length
    step = max(np.linalg.norm((a - u) - foot * e / length), sd)
    out = []
    for k in (0, -1, 1, -4, 4, -16, 16):
        t = min(max(foot + k * step, sd), length - sd) / length
        if t not in out:
            out.append(t)
    return out


def test_cap_kernels_match_their_references():
    from lacero_server.tear import kernels
    rng = np.random.default_rng(13)
    ts = np.empty(len(kernels._CAP_OFFSETS))
    for _ in range(200):
        u, v = rng.normal(size=(2, 3))
        a = u + rng.uniform(-0.2, 1.2) * (v - u) + rng.normal(scale=rng.choice([1e-3, 0.05, 0.5]), size=3)
        sd = rng.choice([1e-3, 0.02, 0.3, 2.0])
        n = kernels._cap_params(a, u, v, sd, ts)
        np.testing.assert_allclose(ts[:n], reference_cap_params(a, u, v, sd), rtol=1e-12, atol=1e-12)
    for _ in range(300):
        tri = rng.normal(size=(3, 3))
        tri[2] = tri[0] + rng.uniform(0.0, 1.0) * (tri[1] - tri[0]) + rng.normal(scale=rng.choice([1e-3, 0.03, 1.0]),
                                                                                 size=3)
        lim = np.sin(np.radians(rng.choice([1.0, 3.0, 30.0])))
        q = reference_min_angle_sine(*tri)
        expect = (q < np.sin(np.radians(1.0))) * kernels._THIN_WEIGHT + (q < lim)
        assert kernels._thin_score(*tri, lim) == expect


def reference_cap_far_params(u, v, planes, gap, sd, ts):
    """ts, then the parameters (from u) where segment uv lies gap (times 1 + 1e-6) from a plane on either side,
    at least sd from either end, repeats dropped."""
    length = np.linalg.norm(v - u)
    out = list(ts)
    for n, d in zip(planes[:, :3], planes[:, 3]):
        su, sv = n @ u - d, n @ v - d
        if su == sv:
            continue
        for g in (gap * (1 + 1e-6), -gap * (1 + 1e-6)):
            t = (g - su) / (sv - su)
            if sd / length <= t <= 1 - sd / length and t not in out:
                out.append(t)
    return out


def test_cap_far_params_match_their_reference():
    from lacero_server.tear import kernels
    rng = np.random.default_rng(17)
    for _ in range(300):
        u, v = rng.normal(size=(2, 3))
        planes = rng.normal(size=(rng.integers(0, 4), 4))
        planes[:, :3] /= np.linalg.norm(planes[:, :3], axis=1)[:, None]
        if len(planes) and rng.uniform() < 0.3:
            planes[0, 3] = planes[0, :3] @ u  # a plane through u
        gap = rng.choice([1e-3, 0.1, 1.0])
        sd = rng.choice([1e-3, 0.05, 0.3])
        ts = np.empty(len(kernels._CAP_OFFSETS) + 2 * len(planes))
        n0 = kernels._cap_params(u + rng.normal(scale=0.1, size=3), u, v, sd, ts)
        n = kernels._cap_far_params(u, v, planes, gap, sd, ts, n0)
        np.testing.assert_allclose(ts[:n], reference_cap_far_params(u, v, planes, gap, sd, ts[:n0]),
                                   rtol=1e-12, atol=1e-12)
        for t in ts[n0:n]:
            assert kernels._append_new(ts, n, t) == n  # (the reference's "t not in out")
            x = u + t * (v - u)
            # gap from one plane (one nearer another is skipped by _fix_caps, as any other point near a plane)
            assert np.abs(np.abs(planes[:, :3] @ x - planes[:, 3]) - gap * (1 + 1e-6)).min() <= 1e-9 * gap


def test_a_cap_beside_a_thin_root_is_split_on_its_long_edge():
    """The bunny's last sliver (width 0.004, step 77), in the plane: a cut edge along the chain 469-3848-3844
    leaves the cap (3848, 469, 1599) of 0.92 degrees in a root of 1.97; the long edge 469-1599 is shared with a
    face of another root. No point inside the root mends it; the split of 469-1599 and a flip do."""
    from lacero_server.tear import kernels
    xy = {469: (0.0, 0.0), 1599: (38.75, 0.0), 3844: (6.54, 1.11), 3848: (3.36, 0.57), 9: (20.0, -30.0)}
    ids = list(xy)
    cap = 1e-3
    tris = [((3848, 469, 1599), 0), ((3844, 3848, 1599), 0), ((469, 9, 1599), 1)]
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
        xy, [(469, 1599, 3844), (469, 9, 1599)], tris, cap)
    cut = np.array([[loc[3848], loc[469], 0], [loc[3844], loc[3848], 0]], np.int64)
    assert reference_min_angle_sine(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG
    area_in = sum(planar_area(lv_pos[lf_v[f]]) for f in range(len(tris)))
    r = kernels._fix_caps(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, 2,
                          0.05 * cap, 0.05, cap, kernels._SIN_1DEG, np.zeros((0, 4)), 0.0, 0.0)
    assert r == 0
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    faces = lf_v[fa]
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in faces) > kernels._SIN_1DEG
    assert cnt[0] == len(ids) + 1  # one point, on the edge 469-1599
    p = lv_pos[len(ids)]
    assert abs(p[1]) < 1e-15 and 0 < p[0] < 38.75 * cap
    assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, fa, roots, area_in)


def reference_cap_kept(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, u, v,
                       sin_fix, ts):
    """Whether a split of edge uv at any of ``ts`` (with its flips, as _fix_caps_under tries it) lowers the thin
    score, each tried on a copy of the local mesh."""
    from lacero_server.tear import kernels
    for t in ts:
        pos, fv, alive, bary, changed, n, tag = (x.copy() for x in (lv_pos, lf_v, lf_alive, lf_bary, lf_changed,
                                                                     cnt, lf_tag))
        n1 = int(n[1])
        ws = np.empty((2 * n1, 9), np.int64)
        fs, inc, pre, sv = ws[:, 0], ws[:, 1], ws[:, 2:4], ws[:, 4:9]
        sv_bary = np.empty((2 * n1, 3, 3))
        nfs, before = 0, 0
        for h in range(n1):
            if alive[h] and kernels._face_edge_slot(fv, h, u, v) >= 0:
                fs[nfs] = h
                before += kernels._thin_score(*(tuple(pos[c]) for c in fv[h]), sin_fix)
                nfs = kernels._save_face(fv, bary, changed, h, sv, sv_bary, nfs)
        pre[:] = -2
        dk, _, _, _ = kernels._try_cap(pos, lv_glob.copy(), fv, alive, lf_root.copy(), tag, bary, changed, n, cut,
                                       len(cut), u, v, float(t), sin_fix, fs, nfs, before, pre, inc, sv, sv_bary)
        if dk < 0:
            return True
    return False


def test_a_cap_no_split_of_its_edge_can_mend_is_known_before_any_try():
    """_cap_futile against trying the split everywhere: the bunny's cap beside a thin root (above), with its
    corners moved at random and the faces across its edges changed or not and cut or not. Where it says no split
    of the long edge helps, none of 49 points along it does; both answers occur."""
    from lacero_server.tear import kernels
    rng = np.random.default_rng(3)
    cap = 1e-3
    seen = {True: 0, False: 0}
    for _ in range(60):
        xy = {469: (0.0, 0.0), 1599: (38.75, 0.0), 3844: tuple(rng.uniform([3, 0.2], [12, 3])),
              3848: tuple(rng.uniform([1, 0.05], [6, 1.5])), 9: (20.0, -rng.uniform(0.3, 30.0))}
        tris = [((3848, 469, 1599), 0), ((3844, 3848, 1599), 0), ((469, 9, 1599), 1)]
        loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
            xy, [(469, 1599, 3844), (469, 9, 1599)], tris, cap, changed=(0, 1))
        lf_changed[1] = rng.random() < 0.5
        lf_changed[2] = rng.random() < 0.5
        edges = [(3848, 469), (3844, 3848)] + ([(3848, 1599)] if rng.random() < 0.3 else [])
        cut = np.array([[loc[a], loc[b], 0] for a, b in edges], np.int64)
        u, v = loc[469], loc[1599]
        for sin_fix in (kernels._SIN_1DEG, kernels._SIN_FIX):
            futile = kernels._cap_futile(lv_pos, lf_v, lf_alive, lf_root, lf_changed, cnt[1], cut, len(cut), u, v,
                                         sin_fix)
            seen[bool(futile)] += 1
            if futile:
                assert not reference_cap_kept(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed,
                                              cnt, cut, u, v, sin_fix, np.linspace(0.02, 0.98, 49))
    assert seen[True] >= 10 and seen[False] >= 10, seen


def test_a_cap_at_a_cut_tip_beside_an_edge_is_split_nearer_the_plane_than_twice_its_snap():
    """After random strokes on the creased box (seed 100, step 35), in the plane: a cut from A runs at about a
    degree beside the root's long edge AB and ends inside the root at T, just beyond a snap cap from AB. The cap
    (A, B, T) keeps its angle of 0.68 degrees at B unless AB is split within about 54 snap caps beyond T's foot,
    and AB is under twice the plane snap from the cut's plane for 65 snap caps beyond it: a point between once and
    twice the snap mends it."""
    from lacero_server.tear import kernels
    cap = 1e-3
    xy = {"A": (0.0, 0.0), "B": (114.06, 0.0), "C": (107.87, 92.39), "T": (34.32, 0.95), "N": (57.0, -80.0)}
    ids = list(xy)
    # the cut's plane, upright, through T and 0.4 snap caps from A (2.2 from B)
    tx, ty = xy["T"]
    th = np.arctan2(ty, tx) - np.arcsin(0.4 / np.hypot(tx, ty))
    planes = np.array([[np.sin(th), -np.cos(th), 0.0, -0.4 * cap]])

    def run(plane_snap):
        loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
            xy, ["ABC", "BAN"], [("ABT", 0), ("BCT", 0), ("CAT", 0), ("BAN", 1)], cap)
        cut = np.array([[loc["A"], loc["T"], 0]], np.int64)
        assert reference_min_angle_sine(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG
        r = kernels._fix_caps(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, 1,
                              0.222 * cap, 0.03, cap, kernels._SIN_FIX, planes, 2.0 * cap, plane_snap)
        assert r == 0
        fa = np.flatnonzero(lf_alive[:cnt[1]])
        return lv_pos, lf_v, lf_bary, lf_root, fa, cnt, roots

    # beyond twice the plane snap only: no point of AB helps
    lv_pos, lf_v, _, _, fa, cnt, _ = run(2.0 * cap)
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) < kernels._SIN_1DEG
    lv_pos, lf_v, lf_bary, lf_root, fa, cnt, roots = run(cap)
    faces = lf_v[fa]
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in faces) > kernels._SIN_1DEG
    assert cnt[0] == len(ids) + 1  # one point, on AB, between once and twice the plane snap from the plane
    p = lv_pos[len(ids)]
    assert abs(p[1]) < 1e-15 and 0 < p[0] < xy["B"][0] * cap
    assert cap <= abs(planes[0, :3] @ p - planes[0, 3]) < 2.0 * cap
    assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, fa, roots, planar_area(roots[0]) + planar_area(roots[1]))


# -- rungs -------------------------------------------------------------------------------------------------------


def assert_cap_splits_leave_a_sliver(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                                     cut, cap):
    """_fix_caps, under 1 degree and under 3, on copies of the local mesh, leaves a face under 1 degree."""
    from lacero_server.tear import kernels
    for sin_fix in (kernels._SIN_1DEG, kernels._SIN_FIX):
        pos, fv, alive, bary, changed, n = (x.copy() for x in (lv_pos, lf_v, lf_alive, lf_bary, lf_changed, cnt))
        assert kernels._fix_caps(pos, lv_glob.copy(), fv, alive, lf_root.copy(), lf_tag.copy(), bary, changed, n,
                                 cut, len(cut), 0.222 * cap, 0.03, cap, sin_fix, np.zeros((0, 4)), 0.0, 0.0) == 0
        fa = np.flatnonzero(alive[:n[1]])
        assert min(reference_min_angle_sine(*pos[f]) for f in fv[fa]) < kernels._SIN_1DEG


def reference_rung_distances(a, ya, b, yb, sd, ratio):
    """Distances along sides a -> ya and b -> yb (from a and from b) of a strip widening away from ab: radii r
    from the corner where the sides' lines come nearest, each gap ratio times r sin(angle) (about parallel sides:
    times |ab|), at least sd, while within 3/4 of either side. Empty when the sides do not part."""
    da = (ya - a) / np.linalg.norm(ya - a)
    db = (yb - b) / np.linalg.norm(yb - b)
    c = da @ db
    if c <= 0:
        return [], []
    if 1 - c * c < 1e-6:
        oa = ob = 0.0
        width_at = lambda r: np.linalg.norm(b - a)  # noqa: E731
    else:
        # the corner: a - oa da and b - ob db nearest each other
        m = np.array([[1.0, -c], [c, -1.0]])
        ta, tb = np.linalg.solve(m, [-(da @ (a - b)), -(db @ (a - b))])
        oa, ob = -ta, -tb
        if oa < -1e-9 * np.linalg.norm(ya - a) or ob < -1e-9 * np.linalg.norm(yb - b):
            return [], []
        oa, ob = max(oa, 0.0), max(ob, 0.0)
        sin = np.sqrt(1 - c * c)
        width_at = lambda r: r * sin  # noqa: E731
    out_a, out_b, r = [], [], max(oa, ob)
    while len(out_a) < 8:
        r += max(ratio * width_at(r), sd)
        if r - oa > 0.75 * np.linalg.norm(ya - a) or r - ob > 0.75 * np.linalg.norm(yb - b):
            break
        out_a.append(r - oa)
        out_b.append(r - ob)
    return out_a, out_b


def test_rung_distances_match_their_reference():
    from lacero_server.tear import kernels
    rng = np.random.default_rng(17)
    xa = np.empty(kernels._MAX_RUNGS)
    xb = np.empty(kernels._MAX_RUNGS)
    seen = set()
    for _ in range(300):
        a = rng.normal(size=3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        b = a + rng.choice([1e-3, 0.05, 0.5]) * rng.normal(size=3)
        ya = a + rng.uniform(0.5, 3.0) * d
        yb = b + rng.uniform(0.5, 3.0) * (d + rng.normal(scale=rng.choice([0.01, 0.1, 0.5]), size=3))
        sd = rng.choice([1e-4, 1e-2, 0.3])
        ratio = rng.choice(kernels._RUNG_RATIOS)
        n = kernels._rung_distances(a, ya, b, yb, sd, ratio, xa, xb)
        ref_a, ref_b = reference_rung_distances(a, ya, b, yb, sd, ratio)
        np.testing.assert_allclose(xa[:n], ref_a, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(xb[:n], ref_b, rtol=1e-9, atol=1e-12)
        seen.add(min(n, 2))
    assert seen == {0, 1, 2}  # sides that meet, one rung, several


def test_a_needle_left_by_a_cut_near_a_thin_corner_is_mended_by_rungs():
    """A cut (x = 3 snap caps) across the thin corner V of a root of 3.4 degrees (V, B, C) keeps a strip whose
    narrow end c1 c2 is 0.18 snap caps: its triangulation (c1, B, C), (c1, C, c2) has a face of 0.6 degrees, and
    no flip, split of its long edge or point inside the root mends it. Points on the strip's two sides, c1 -> B
    and c2 -> C, do; the faces of the roots beyond them, (V, N1, B) and (V, C, N2), are split at the same points
    and stay above 1 degree."""
    from lacero_server.tear import kernels
    cap = 1e-3
    xy = {"V": (0.0, 0.0), "B": (40.0, 0.0), "C": (20.0, 1.2), "c1": (3.0, 0.0), "c2": (3.0, 0.18),
          "N1": (20.0, -30.0), "e1": (3.0, -4.5), "N2": (5.0, 20.0), "e2": (3.0, 12.0)}
    tris = [(("c1", "B", "C"), 0), (("c1", "C", "c2"), 0), (("c1", "e1", "N1"), 1), (("c1", "N1", "B"), 1),
            (("c2", "C", "N2"), 2), (("c2", "N2", "e2"), 2)]
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
        xy, ["VBC", ("V", "N1", "B"), ("V", "C", "N2")], tris, cap, changed=(0, 1, 2))
    cut = np.array([[loc["c1"], loc["c2"], 0], [loc["e1"], loc["c1"], 0], [loc["c2"], loc["e2"], 0]], np.int64)
    n_in = cnt[0]
    area = sum(planar_area(lv_pos[lf_v[f]]) for f in range(len(tris)))
    assert reference_min_angle_sine(*lv_pos[lf_v[1]]) < kernels._SIN_1DEG
    assert kernels._rail(lf_v, lf_alive, lf_root, cnt[1], cut, 3, 1, loc["c1"], loc["C"]) == loc["B"]
    assert kernels._rail(lf_v, lf_alive, lf_root, cnt[1], cut, 3, 1, loc["c2"], loc["C"]) == loc["C"]
    assert_cap_splits_leave_a_sliver(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                                     cut, cap)  # nothing else mends it
    ncut = np.array([3], np.int64)
    r = kernels._fix_needles(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut,
                             0.222 * cap, 0.03, cap)
    assert r == 0
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > kernels._SIN_1DEG
    # the new points pair up, one on each side, at the same distance from the corner V
    new = lv_pos[n_in:cnt[0]] / cap
    on_b = new[np.abs(new[:, 1]) < 1e-12]
    on_c = new[np.abs(new[:, 1]) >= 1e-12]
    assert len(on_b) == len(on_c) >= 1
    assert np.all((on_b[:, 0] > 3.0) & (on_b[:, 0] < 40.0))
    side = np.subtract(xy["C"], xy["c2"])
    off = on_c[:, :2] - xy["c2"]
    assert np.allclose(off[:, 0] * side[1] - off[:, 1] * side[0], 0.0, atol=1e-9)  # on c2 -> C
    np.testing.assert_allclose(np.sort(on_b[:, 0]), np.sort(np.linalg.norm(on_c[:, :2], axis=1)), rtol=1e-9)
    assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, fa, roots, area)


# -- apexes ------------------------------------------------------------------------------------------------------


CREASED_CAP_XY = {"A": (0.0, 0.0), "B": (155.0, 0.0), "C": (124.0, 62.0), "P": (60.0, 30.0), "Q": (147.25, 15.5),
                  "X": (73.0, 0.96), "N": (77.0, -60.0)}
CREASED_CAP_TRIS = [("ABX", 0), ("AXP", 0), ("XBQ", 0), ("XQC", 0), ("XCP", 0), ("ANB", 1)]


def creased_cap(cap, changed=(0,)):
    """The creased box's cap of seed 101, step 36, in the plane (see the tests below): (loc, roots, lv_pos,
    lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, area), X an existing vertex, the
    faces of the roots in ``changed`` changed by the step."""
    mesh = planar_local_mesh(CREASED_CAP_XY, ["ABC", "ANB"], CREASED_CAP_TRIS, cap, changed)
    loc, roots = mesh[0], mesh[1]
    cut = np.array([[loc["P"], loc["X"], 0], [loc["X"], loc["Q"], 0]], np.int64)
    return (*mesh, cut, planar_area(roots[0]) + planar_area(roots[1]))


def fix_apexes(loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut,
               cap, origin=None, bary_out=math.inf):
    """kernels._fix_apexes on a planar local mesh whose root faces ``roots`` (corner names) are the tissue's
    faces, at its vertices' places; ``origin`` lists the input face each root was cut from (its own by
    default)."""
    vertex_pos = lv_pos.copy()
    face_vert = np.array([[loc[g] for g in r] for r in roots], np.int64)
    cand = np.arange(len(roots), dtype=np.int64)
    face_origin = np.arange(len(roots), dtype=np.int64) if origin is None else np.asarray(origin, np.int64)
    return kernels._fix_apexes(vertex_pos, face_vert, cand, face_origin, lv_pos, lv_glob, lf_v, lf_alive, lf_root,
                               lf_tag, lf_bary, lf_changed, cnt, cut, ncut, cap, bary_out)


def test_a_new_point_just_beyond_a_snap_from_a_long_edge_is_moved_onto_it():
    """After random strokes on the creased box (seed 101, step 36), in the plane: the cut P -> X -> Q turns at X,
    a point the step made 0.96 snap caps from the root's long edge AB, beyond the snap. The cap (A, B, X) has
    0.75 and 0.67 degrees at A and B; no split of AB mends it (each half keeps its angle at A or B) and no flip
    does. Moving X onto AB does: the cap goes and the face across AB is split at X."""
    from lacero_server.tear import kernels
    cap = 1e-3
    tris = CREASED_CAP_TRIS
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, area = \
        creased_cap(cap)
    lv_glob[loc["X"]] = -1  # made by the step
    assert reference_min_angle_sine(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG
    assert_cap_splits_leave_a_sliver(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                                     cut, cap)
    n_in = cnt[0]
    assert fix_apexes(loc, ["ABC", "ANB"], lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                      cut, 2, cap) == 0
    assert cnt[0] == n_in  # no new point: X moved
    np.testing.assert_allclose(lv_pos[loc["X"]], (0.073, 0.0, 0.0), rtol=0, atol=1e-15)
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert len(fa) == len(tris)  # the cap went, the face across AB was split in two
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > kernels._SIN_1DEG
    assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, fa, roots, area)
    # an existing vertex there never moves
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, area = \
        creased_cap(cap)
    before = lv_pos.copy()
    assert fix_apexes(loc, ["ABC", "ANB"], lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                      cut, 2, cap) == 0
    np.testing.assert_array_equal(lv_pos, before)


# The cap of the test above, with its root ABC cut by an earlier step along A -> D through X (D on BC): X, a
# point this step made on that edge, has faces in both roots, ABD and ADC.
TWO_ROOT_XY = {"A": (0.0, 0.0), "B": (155.0, 0.0), "C": (124.0, 62.0), "D": (155.0 - 31.0 * 0.96 * 155.0 / 73.48 / 62.0,
                                                                      0.96 * 155.0 / 73.48), "X": (73.0, 0.96),
               "N": (77.0, -60.0)}
TWO_ROOT_TRIS = [("ABX", 0), ("XBD", 0), ("AXC", 1), ("XDC", 1), ("ANB", 2)]


@pytest.mark.parametrize("case", ["one input face", "two input faces", "bary_out"])
def test_a_new_point_on_an_edge_between_two_roots_moves_onto_the_long_edge(case):
    """A cap (A, B, X) as above, X on the edge an earlier step made inside the input face (ABD and ADC are both
    cut from ABC). Moving X onto AB mends it: X's coordinates in ABD are those of AB's ends, interpolated; in ADC
    they are extrapolated, just outside its edge AD, and still give X's place (exact for attributes linear
    across the input face). Where the two roots were cut from different input faces, or the extrapolation
    reaches beyond ``bary_out``, X stays."""
    cap = 1e-3
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
        TWO_ROOT_XY, ["ABD", "ADC", "ANB"], TWO_ROOT_TRIS, cap, changed=(0, 1))
    np.testing.assert_allclose(np.cross(lv_pos[loc["D"]] - lv_pos[loc["A"]], lv_pos[loc["X"]] - lv_pos[loc["A"]])[2],
                               0.0, atol=1e-18)  # X on AD
    lv_glob[loc["X"]] = -1  # made by the step
    area = sum(planar_area(r) for r in roots)
    assert reference_min_angle_sine(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG
    before = lv_pos.copy()
    origin, bary_out = {"one input face": ([0, 0, 1], math.inf), "two input faces": ([0, 1, 2], math.inf),
                        "bary_out": ([0, 0, 1], 1e-3)}[case]
    cut = np.zeros((1, 3), np.int64)
    assert fix_apexes(loc, ["ABD", "ADC", "ANB"], lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
                      lf_changed, cnt, cut, 0, cap, origin, bary_out) == 0
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    if case != "one input face":
        np.testing.assert_array_equal(lv_pos, before)
        assert len(fa) == len(TWO_ROOT_TRIS)
        return
    np.testing.assert_allclose(lv_pos[loc["X"]], (0.073, 0.0, 0.0), rtol=0, atol=1e-15)
    assert len(fa) == len(TWO_ROOT_TRIS)  # the cap went, the face across AB was split in two
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > kernels._SIN_1DEG
    for f in fa:  # every corner where its root's coordinates say, interpolated or extrapolated
        np.testing.assert_allclose(lf_bary[f] @ roots[lf_root[f]], lv_pos[lf_v[f]], atol=1e-15)
    x_in = {int(lf_root[f]): lf_bary[f][lf_v[f] == loc["X"]][0] for f in fa}
    assert x_in[0].min() >= 0.0 and x_in[2].min() >= 0.0  # inside ABD and ANB
    ad = lv_pos[loc["D"]] - lv_pos[loc["A"]]

    def beyond_ad(g):
        return np.cross(ad, lv_pos[loc[g]] - lv_pos[loc["A"]])[2] / np.linalg.norm(ad)

    # just outside ADC: C's coordinate is X's distance beyond AD over C's
    assert x_in[1][2] == pytest.approx(beyond_ad("X") / beyond_ad("C"), rel=1e-9) and -0.02 < x_in[1][2] < 0.0
    assert sum(planar_area(lv_pos[lf_v[f]]) for f in fa) == pytest.approx(area, rel=1e-12)
    _, count = edge_counts(lf_v[fa])
    assert count.max() <= 2


def test_a_cap_whose_apex_cannot_move_is_flipped_across_the_root_edge():
    """The cap (A, B, X) of the test above with X an existing vertex, which never moves: its long edge AB is the
    edge between two roots, which no same-root pass may flip. It is flipped with the face across (A, N, B) of the
    other root: (A, N, X) and (N, B, X), both of that root, every angle over 1 degree; X's coordinates in it are
    those of X, just outside its edge AB."""
    from lacero_server.tear import kernels
    cap = 1e-3
    tris = CREASED_CAP_TRIS
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, area = \
        creased_cap(cap)
    vertex_pos = lv_pos.copy()  # the input mesh: its vertices are the local ones, its faces the two roots
    face_vert = np.array([[loc[g] for g in r] for r in ("ABC", "ANB")], np.int64)
    cand = np.array([0, 1], np.int64)
    before = lv_pos.copy()
    assert kernels._flip_caps_across(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag,
                                     lf_bary, lf_changed, cnt, cut, 2, cap) == 0
    np.testing.assert_array_equal(lv_pos, before)  # nothing moved
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert cnt[1] == len(tris) == len(fa)  # a flip: no face made
    faces = {tuple(np.roll(lf_v[f], -int(np.argmin(lf_v[f])))): lf_root[f] for f in fa}
    assert faces[(loc["A"], loc["N"], loc["X"])] == 1 and faces[(loc["B"], loc["X"], loc["N"])] == 1
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > kernels._SIN_1DEG
    assert lf_changed[fa].all()  # the face across is written too
    # a manifold patch of the same area; X's coordinates in root 1 put it 0.96 / 60 of N's height outside AB
    flipped = [f for f in fa if lf_root[f] == 1]
    assert lf_bary[flipped].min() == pytest.approx(-0.96 / 60.0, rel=1e-9)
    for f in flipped:
        np.testing.assert_allclose(lf_bary[f] @ roots[1], lv_pos[lf_v[f]], atol=1e-15)
    others = [f for f in fa if lf_root[f] == 0]
    assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, np.array(others), roots, area - sum(
        planar_area(lv_pos[lf_v[f]]) for f in flipped))
    assert sum(planar_area(lv_pos[lf_v[f]]) for f in fa) == pytest.approx(area, rel=1e-12)
    _, count = edge_counts(lf_v[fa])
    assert count.max() <= 2


def test_two_cut_edges_side_by_side_merge_into_one():
    """After random strokes on the sphere (seed 113, step 93), in the plane: the cut runs from T to x and from T
    to y, points the step made 0.1 snap caps apart, so the face (x, y, T) between the two cut edges has 0.7
    degrees at T. Merging x into y removes it and the face across xy, and the two cut edges become one. If x and
    y existed before the step, nothing changes: no vertex moves. A cut broken between x and y (creased box, seed
    122, step 49: T -> x and y -> B) is joined by the same merge."""
    from lacero_server.tear import kernels
    cap = 1e-3
    xy = {"A": (92.0, 14.0), "B": (108.0, 14.0), "T": (100.0, 28.0), "D": (100.05, 18.8), "x": (100.0, 20.0),
          "y": (100.1, 20.0)}
    tris = [("xyT", 0), ("yxD", 0), ("ADx", 0), ("AxT", 0), ("DBy", 0), ("yBT", 0), ("ABD", 0)]

    def run(new, cut_edges=("Tx", "Ty")):
        loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
            xy, ["ABT"], tris, cap)
        for g in new:
            lv_glob[loc[g]] = -1
        cut = np.zeros((8, 3), np.int64)
        cut[:2] = [[loc[a], loc[b], 0] for a, b in cut_edges]
        ncut = np.array([2], np.int64)
        vertex_pos = lv_pos.copy()
        face_vert = np.array([[loc["A"], loc["B"], loc["T"]]], np.int64)
        before = lv_pos.copy()
        thin = [reference_min_angle_sine(*lv_pos[f]) < kernels._SIN_1DEG for f in lf_v[:cnt[1]]]
        assert thin == [True] + [False] * (len(tris) - 1)  # the face between the cut edges only
        assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, np.arange(cnt[1]), roots, planar_area(roots[0]))
        kernels._merge_close_points(vertex_pos, face_vert, np.array([0], np.int64), lv_pos, lv_glob, lf_v, lf_alive,
                                    lf_root, lf_bary, lf_changed, cnt, cut, ncut, np.array([[1.0, 0.0, 0.0, 0.1]]),
                                    np.zeros((0, 5)), 0, np.full(3, -1.0), np.full(3, 1.0), 3 * cap, cap)
        np.testing.assert_array_equal(lv_pos, before)
        return loc, roots, lv_pos, lf_v, lf_alive, lf_bary, lf_root, cnt, cut[:ncut[0]]

    loc, roots, lv_pos, lf_v, lf_alive, lf_bary, lf_root, cnt, cut = run(new=("x", "y"))
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert len(fa) == len(tris) - 2
    assert loc["x"] not in lf_v[fa]
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > kernels._SIN_1DEG
    assert sorted(cut[0, :2]) == sorted((loc["T"], loc["y"])) and len(cut) == 1
    assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, fa, roots, planar_area(roots[0]))

    loc, roots, lv_pos, lf_v, lf_alive, lf_bary, lf_root, cnt, cut = run(new=())
    assert lf_alive[:cnt[1]].all() and len(cut) == 2

    loc, roots, lv_pos, lf_v, lf_alive, lf_bary, lf_root, cnt, cut = run(new=("x", "y"), cut_edges=("Tx", "yB"))
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert len(fa) == len(tris) - 2
    assert sorted(map(sorted, cut[:, :2].tolist())) == sorted([sorted((loc["T"], loc["y"])),
                                                               sorted((loc["y"], loc["B"]))])
    assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, fa, roots, planar_area(roots[0]))


def test_a_face_the_cut_runs_around_stays_attached_across_its_longest_cut_edge():
    """A face (a, b, c) beside an old tear ab, whose corners all snapped onto this step's cut: the cut runs
    along bc and ca, and would free the face, which the blade never did. Its longest cut edge bc leaves the cut;
    a face still attached across an edge is left alone."""
    from lacero_server.tear import kernels
    cap = 1e-3
    xy = {"a": (0.0, 0.0), "b": (10.0, 0.0), "c": (3.0, 0.5), "d": (6.0, 5.0), "e": (-4.0, 4.0)}
    tris = [("abc", 0), ("cbd", 0), ("acd", 0), ("ade", 0)]

    def run(cut_edges):
        loc, roots, lv_pos, lv_glob, lf_v, lf_alive, *_, cnt = planar_local_mesh(xy, ["abd"], tris, cap)
        cut = np.zeros((8, 3), np.int64)
        cut[:len(cut_edges)] = [[loc[u], loc[v], 0] for u, v in cut_edges]
        ncut = np.array([len(cut_edges)], np.int64)
        kernels._keep_faces_attached(lv_pos, lv_glob, lf_v, lf_alive, cnt, cut, ncut, np.array([[0.0, 1.0, 0.0, 0.0]]),
                                     np.zeros((0, 5)), np.full(3, -1.0), np.full(3, 1.0), 0.1)
        names = {i: g for g, i in loc.items()}
        return sorted("".join(sorted(names[u] + names[v])) for u, v in cut[:ncut[0], :2])

    assert run(["bc", "ca"]) == ["ac"]  # no face across ab: the face now hangs on across bc (7.0 > 3.0 caps)
    assert run(["bc"]) == ["bc"]  # attached across ca: nothing to do


def test_a_cap_whose_flip_would_fold_gets_a_point_inside_the_quad():
    """After random strokes on the thin plate (seed 131), in the plane: the cap (u, v, a) has 0.53 degrees at v,
    and the face across uv, of another root, reaches past v to c, so the quad (u, c, v, a) is not convex and
    uv cannot be flipped. A point inside it, in that root's plane, fanned to its four corners, leaves no face
    under 1 degree: the four faces belong to that root and keep the quad's area."""
    from lacero_server.tear import kernels
    cap = 1e-3
    xy = {"u": (0.0, 0.0), "v": (28.887, 0.0), "a": (6.94, 0.205), "c": (52.303, -2.808)}
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
        xy, ["uva", "vuc"], [("uva", 0), ("vuc", 1)], cap)
    area = planar_area(roots[0]) + planar_area(roots[1])
    assert reference_min_angle_sine(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG
    vertex_pos = lv_pos.copy()
    face_vert = np.array([[loc[g] for g in r] for r in ("uva", "vuc")], np.int64)
    cut = np.zeros((1, 3), np.int64)
    assert kernels._flip_caps_across(vertex_pos, face_vert, np.array([0, 1], np.int64), lv_pos, lv_glob, lf_v,
                                     lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, 0, cap) == 0
    assert cnt[0] == 5 and lv_glob[4] == -1  # one point made
    assert lv_pos[4, 2] == 0.0
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert len(fa) == 4 and (lf_root[fa] == 1).all() and lf_changed[fa].all()
    assert (lf_v[fa] == 4).any(axis=1).all()
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > kernels._SIN_1DEG
    for f in fa:  # a lies outside root 1, just beyond uv: its coordinates there have a negative component
        np.testing.assert_allclose(lf_bary[f] @ roots[1], lv_pos[lf_v[f]], atol=1e-15)
    assert lf_bary[fa].min() < 0
    assert sum(planar_area(lv_pos[lf_v[f]]) for f in fa) == pytest.approx(area, rel=1e-12)
    assert all(planar_area(lv_pos[lf_v[f]]) > 0 for f in fa)
    _, count = edge_counts(lf_v[fa])
    assert count.max() <= 2


def test_a_cap_whose_flip_would_fold_gets_a_point_inside_the_quad_within_one_root():
    """The cap and quad of the test above inside one root (P, Q, R): the same point inside the quad mends the
    cap, every corner inside the root. (Per step on random strokes, such quads inside one root took the faces
    under 1 degree that steps wrote from 88 to 83, and no step wrote more.)"""
    cap = 1e-3
    xy = {"u": (0.0, 0.0), "v": (28.887, 0.0), "a": (6.94, 0.205), "c": (52.303, -2.808), "P": (-10.0, -20.0),
          "Q": (70.0, -20.0), "R": (20.0, 40.0)}
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
        xy, ["PQR"], [("uva", 0), ("vuc", 0)], cap)
    area = sum(planar_area(lv_pos[f]) for f in lf_v[:2])
    assert reference_min_angle_sine(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG
    vertex_pos = lv_pos.copy()
    face_vert = np.array([[loc[g] for g in "PQR"]], np.int64)
    assert kernels._flip_caps_across(vertex_pos, face_vert, np.array([0], np.int64), lv_pos, lv_glob, lf_v,
                                     lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, np.zeros((1, 3), np.int64),
                                     0, cap) == 0
    s = len(xy)
    assert cnt[0] == s + 1 and lv_glob[s] == -1  # one point made
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert len(fa) == 4 and (lf_root[fa] == 0).all() and lf_changed[fa].all()
    assert (lf_v[fa] == s).any(axis=1).all()
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > kernels._SIN_1DEG
    assert_patch_is_sound(lv_pos, lf_v, lf_bary, lf_root, fa, roots, area)


@pytest.mark.parametrize("changed, flipped", [((1,), True), ((), False)])
def test_a_cap_an_earlier_step_left_is_flipped_beside_a_face_this_step_changed(changed, flipped):
    """The cap of the cross-root flip test above, left by an earlier step: it is flipped when this step changed
    the face across its long edge, and left alone when the step changed neither."""
    from lacero_server.tear import kernels
    cap = 1e-3
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, area = \
        creased_cap(cap, changed)
    face_vert = np.array([[loc[g] for g in r] for r in ("ABC", "ANB")], np.int64)
    before = lf_v.copy()
    assert kernels._flip_caps_across(lv_pos.copy(), face_vert, np.array([0, 1], np.int64), lv_pos, lv_glob, lf_v,
                                     lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, 2, cap) == 0
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert (min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > kernels._SIN_1DEG) == flipped
    if flipped:
        assert lf_changed[[0, 5]].all()  # both faces are written
    else:
        np.testing.assert_array_equal(lf_v, before)


def test_an_apex_is_not_moved_where_a_face_at_it_would_go_flat():
    """On spot (random strokes, seed 5, width 0) an apex move made a face of zero area: the point x moved onto
    the edge uv while another face at x, (p, u, x), has p on the line through u and v. The move would still
    leave fewer faces under 1 degree (the cap goes, and the flat face counts as one sliver), so it must be
    refused outright: x stays, and no face is flat."""
    cap = 1e-3
    # p a hair off the line, as rounding put it there: the face does not fold, it goes flat
    xy = {"p": (-30.0, 1e-7), "u": (0.0, 0.0), "v": (100.0, 0.0), "x": (40.0, 0.5), "C": (40.0, 60.0),
          "N": (40.0, -60.0)}
    tris = [("uvx", 0), ("pux", 0), ("xvC", 0), ("pxC", 0), ("pNu", 1), ("uNv", 1)]
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = planar_local_mesh(
        xy, ["pvC", "pNv"], tris, cap)
    lv_glob[loc["x"]] = -1  # made by the step
    assert all(planar_area(lv_pos[f]) > 0 for f in lf_v[:cnt[1]])
    before = lv_pos.copy()
    assert fix_apexes(loc, ["pvC", "pNv"], lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                      np.zeros((1, 3), np.int64), 0, cap) == 0
    np.testing.assert_array_equal(lv_pos, before)
    fa = np.flatnonzero(lf_alive[:cnt[1]])
    assert min(reference_min_angle_sine(*lv_pos[f]) for f in lf_v[fa]) > 1e-6


# -- the record's order ------------------------------------------------------------------------------------------


def reference_homes_first(faces, bary, new):
    """The order of :func:`kernels._homes_first`, told plainly: the first face left that is ready (each of its
    new vertices inside its root, or written before) goes next, or the first face left when none is."""
    left = list(range(len(faces)))
    order, written = [], set()

    def ready(i):
        return all(v not in new or v in written or -bary[i][c].min() <= 1e-9 for c, v in enumerate(faces[i]))

    while left:
        i = next((i for i in left if ready(i)), left[0])
        left.remove(i)
        order.append(i)
        written.update(faces[i])
    return order


def test_the_record_writes_each_new_vertex_first_inside_its_root_as_the_reference_orders():
    """Random faces over 8 vertices, some new, some corners outside their root: the kernel's order is the
    reference's. Most draws need no change; the rest are reordered, and then every new vertex with a face it
    lies inside is first written in one, unless a cycle leaves none ready."""
    rng = np.random.default_rng(3)
    moved = 0
    for _ in range(300):
        nlv, nf = 8, int(rng.integers(1, 12))
        lf_v = np.array([rng.choice(nlv, 3, replace=False) for _ in range(nf)], np.int64)
        lf_bary = rng.dirichlet(np.ones(3), size=(nf, 3))
        outside = rng.random((nf, 3)) < 0.15
        lf_bary[outside, 0] -= 0.05 + lf_bary[outside, 0]  # just outside the root
        lv_glob = np.where(rng.random(nlv) < 0.6, -1, np.arange(nlv))
        fs = rng.permutation(nf)[: int(rng.integers(1, nf + 1))].astype(np.int64)
        got = fs.copy()
        kernels._homes_first(lf_v, lf_bary, lv_glob, got, len(got), nlv)
        new = {v for v in range(nlv) if lv_glob[v] < 0}
        want = fs[reference_homes_first([lf_v[f].tolist() for f in fs], [lf_bary[f] for f in fs], new)]
        np.testing.assert_array_equal(got, want)
        moved += not np.array_equal(got, fs)
    assert 20 < moved < 300


# -- straight lips ---------------------------------------------------------------------------------------------


def reference_triangulations(m):
    """Every triangulation of a convex m-gon's corner indices 0..m-1, as lists of (i, k, j) faces: the side
    (0, m - 1) lies in one face (0, k, m - 1), and each side of it is triangulated the same way."""
    def of(i, j):
        if j - i < 2:
            return [[]]
        return [left + [(i, k, j)] + right for k in range(i + 1, j) for left in of(i, k) for right in of(k, j)]
    return of(0, m - 1)


def reference_best_triangulation(poly):
    """The largest smallest-angle sine over the triangulations of polygon ``poly`` whose faces are all
    counter-clockwise and not flat; -1 if there is none."""
    best = -1.0
    for tris in reference_triangulations(len(poly)):
        q = 2.0
        for i, k, j in tris:
            a, b, c = (np.append(poly[x], 0.0) for x in (i, k, j))
            if np.cross(b - a, c - a)[2] <= 0.0:
                q = -1.0
                break
            q = min(q, reference_min_angle_sine(a, b, c))
        if q > 1e-6:
            best = max(best, q)
    return best


def lip_polygons():
    """Polygons a dropped point leaves: a lip point's neighbours along a straight lip with the faces fanned to
    the vertices across (a thin one, a wide one, one reaching round a corner), and the cavities above."""
    thin = np.array([[17.6, 0.0], [-12.0, 0.91], [-12.0, 0.0]])  # the polygon (b_end, P, b0), in snap caps
    wide = np.array([[4.0, 0.0], [3.0, 2.5], [0.5, 3.0], [-2.0, 1.0], [-3.0, 0.0]])
    corner = np.array([[2.0, 0.0], [2.0, 1.0], [0.0, 1.2], [-1.0, 3.0], [-1.5, 0.2], [-2.0, 0.0]])
    notch = np.array([[3.0, 0.0], [1.0, 1.0], [0.0, 0.2], [-1.0, 1.0], [-3.0, 0.0]])  # no fan from 0.2 helps
    return [thin, wide, corner, notch] + steiner_polygons()


def test_best_triangulation_matches_brute_force():
    from lacero_server.tear import kernels
    for poly in lip_polygons():
        m = len(poly)
        tri = np.empty((m - 2, 3), np.int64)
        q = kernels._best_triangulation(poly[:, 0].copy(), poly[:, 1].copy(), m, tri, *triangulation_scratch(m))
        ref = reference_best_triangulation(poly)
        assert q == pytest.approx(ref, rel=1e-12)
        # its faces: counter-clockwise, tiling the polygon, their worst angle the one it returned
        faces = [np.column_stack([poly[list(t)], np.zeros(3)]) for t in tri]
        assert all(planar_area(f) > 0 for f in faces)
        assert sum(planar_area(f) for f in faces) == pytest.approx(planar_area_of(poly), rel=1e-12)
        assert min(reference_min_angle_sine(*f) for f in faces) == pytest.approx(q, rel=1e-12)
    # a polygon no triangulation keeps counter-clockwise (a clockwise triangle)
    tri = np.empty((1, 3), np.int64)
    assert kernels._best_triangulation(np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]), 3, tri,
                                       *triangulation_scratch(3)) == -1.0


def triangulation_scratch(m):
    """Scratch for _best_triangulation, filled with garbage (the kernel must set what it reads)."""
    return np.full((m + 2, m + 2), 7.0), np.full((m + 2, m + 2), 5, np.int64), np.full((m, 2), 3, np.int64)


def planar_area_of(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


# After random strokes on the shared bunny (seed 1, 2 mm gap): the gap's straight side y = 0 from b0 to b_end,
# with a point every 4 snap caps where one step's box ended and the next began, and P, 0.91 snap caps above it,
# the one vertex across the narrow piece left of an input face. Every point on the side kept a face fanned to P;
# the farther ones were under 1 degree. Q is a vertex beyond P's edge to b_end.
LIP_XS = [-7.981, -3.993, -0.005, 3.983, 7.971, 11.959, 15.947]
LIP_XY = {"b0": (-11.969, 0.0), **{f"b{i + 1}": (x, 0.0) for i, x in enumerate(LIP_XS)}, "be": (17.629, 0.0),
          "P": (-11.955, 0.909), "Q": (10.0, 6.0)}
LIP_CHAIN = ["b0"] + [f"b{i + 1}" for i in range(len(LIP_XS))] + ["be"]


def straight_lip(cap, origins=None, lift=0.0, closed=False):
    """The piece above in the plane: (loc, roots, lv_pos, ..., cnt, vertex_pos, face_vert, cand, face_origin).
    The fan's faces left of b4 were cut from the face (b0, b4, P), those right of it from (b4, b_end, P), and
    these two from one input face. The points on the side were made by earlier steps (slots from 100 on);
    ``lift`` moves b4 off the line, in snap caps; ``origins`` gives each root's input face."""
    xy = dict(LIP_XY)
    xy["b4"] = (xy["b4"][0], lift)
    n = len(LIP_CHAIN) - 1
    roots = [("b0", "b4", "P"), ("b4", "be", "P")]
    tris = [((LIP_CHAIN[i], LIP_CHAIN[i + 1], "P"), int(i >= 4)) for i in range(n)]
    if closed:  # the points lie inside the tissue: faces below them too, fanned to S
        xy["S"] = (3.0, -8.0)
        roots += [("b4", "b0", "S"), ("be", "b4", "S")]
        tris += [((LIP_CHAIN[i + 1], LIP_CHAIN[i], "S"), 2 + int(i >= 4)) for i in range(n)]
    roots.append(("P", "be", "Q"))
    tris.append((("P", "be", "Q"), len(roots) - 1))
    mesh = planar_local_mesh(xy, roots, tris, cap, changed=range(len(roots)), nv=24, nf=32)
    loc, lv_glob = mesh[0], mesh[3]
    for g in LIP_CHAIN[1:-1]:
        lv_glob[loc[g]] = 100 + loc[g]
    return with_roots(mesh, roots, origins)


def with_roots(mesh, roots, origins=None):
    """:func:`planar_local_mesh`'s output with what _drop_straight_points reads of the tissue: each local vertex
    that has a slot (``lv_glob >= 0``) at that slot of vertex_pos, the roots as the candidate faces, and each
    root's input face (``origins``, all 0 by default)."""
    loc, lv_pos, lv_glob = mesh[0], mesh[2], mesh[3]
    vertex_pos = np.zeros((200, 3))
    for i in loc.values():
        if lv_glob[i] >= 0:
            vertex_pos[lv_glob[i]] = lv_pos[i]
    face_vert = np.array([[lv_glob[loc[g]] for g in t] for t in roots], np.int32)
    face_origin = np.zeros(len(roots), np.int32) if origins is None else np.asarray(origins, np.int32)
    return (*mesh, vertex_pos, face_vert, np.arange(len(roots), dtype=np.int32), face_origin)


def drop_straight_points(cap, lip):
    from lacero_server.tear import kernels
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, vertex_pos, face_vert, \
        cand, face_origin = lip
    planes = np.array([[0.0, 0.0, 1.0, 0.0]])
    kernels._drop_straight_points(vertex_pos, face_vert, cand, face_origin, 100, lv_pos, lv_glob, lf_v, lf_alive,
                                  lf_root, lf_tag, lf_bary, lf_changed, cnt, np.zeros((0, 3), np.int64), 0, planes,
                                  np.zeros((0, 5)), 0, np.full(3, -1.0), np.full(3, 1.0), 3.0 * cap, cap, 0.02 * cap,
                                  kernels.BARY_OUT_RENORMALISED)
    return np.flatnonzero(lf_alive[:cnt[1]])


def test_points_on_a_straight_lip_are_dropped():
    """The piece above: every point on the straight side is dropped. The piece is one face (b0, b_end, P) at
    1.76 degrees, beside the face across P's edge; no face under 1 degree is left. The new face's corners lie
    outside its root, (b0, b4, P) or (b4, b_end, P), in its plane: its coordinates there give their positions
    back, and none is under -3 or over 4 (the limit for a tissue with normals)."""
    from lacero_server.tear import kernels
    cap = 1e-3
    lip = straight_lip(cap)
    loc, lv_pos, lf_v, lf_bary, lf_root = lip[0], lip[2], lip[4], lip[8], lip[6]
    before = [reference_min_angle_sine(*lv_pos[lf_v[f]]) for f in range(len(LIP_CHAIN) - 1)]
    assert min(before) < kernels._SIN_1DEG
    fa = drop_straight_points(cap, lip)
    faces = {frozenset(lf_v[f].tolist()) for f in fa}
    assert faces == {frozenset(loc[g] for g in ("b0", "be", "P")), frozenset(loc[g] for g in ("P", "be", "Q"))}
    angles = [reference_min_angle_sine(*lv_pos[lf_v[f]]) for f in fa]
    assert min(angles) == pytest.approx(np.sin(np.arctan2(0.909, 17.629 + 11.969)), rel=1e-2)
    vertex_pos, face_vert = lip[11], lip[12]
    for f in fa:
        root = vertex_pos[face_vert[lip[13][lf_root[f]]]]
        np.testing.assert_allclose(lf_bary[f] @ root, lv_pos[lf_v[f]], rtol=0, atol=1e-15)
        assert planar_area(lv_pos[lf_v[f]]) > 0
        assert -3.0 <= lf_bary[f].min() and lf_bary[f].max() <= 4.0
    assert min(lf_bary[f].min() for f in fa) < -0.5  # extrapolated
    _, count = edge_counts(lf_v[fa])
    assert count.max() <= 2


def test_points_inside_the_tissue_with_a_sliver_around_them_are_dropped():
    """The same points with faces below them as well, fanned to S: each lies inside the tissue. Those with a
    face under 1 degree around them (b4 to b7, the faces above reach 1.09 degrees at b3) are dropped; the others
    stay, as a point inside the tissue is only dropped to mend a sliver. No face under 1 degree is left: the
    thinnest is (b_end, P, b3), at 1.76 degrees."""
    from lacero_server.tear import kernels
    cap = 1e-3
    lip = straight_lip(cap, closed=True)
    loc, lv_pos, lf_v = lip[0], lip[2], lip[4]
    fa = drop_straight_points(cap, lip)
    used = {int(v) for v in lf_v[fa].ravel()}
    assert used == {loc[g] for g in ("b0", "b1", "b2", "b3", "be", "P", "S", "Q")}
    assert min(reference_min_angle_sine(*lv_pos[lf_v[f]]) for f in fa) > kernels._SIN_1DEG
    area = sum(planar_area(lv_pos[lf_v[f]]) for f in range(2 * (len(LIP_CHAIN) - 1) + 1))
    assert sum(planar_area(lv_pos[lf_v[f]]) for f in fa) == pytest.approx(area, rel=1e-12)
    _, count = edge_counts(lf_v[fa])
    assert count.max() <= 2


@pytest.mark.parametrize("case", ["two input faces", "off the line"])
def test_points_off_a_straight_lip_or_between_input_faces_stay(case):
    """The same piece, with the fan's faces from two input faces, or b4 1.5 snap caps off the line: the points
    whose faces are not all from one input face, or that lie off the line between their neighbours, stay."""
    cap = 1e-3
    if case == "two input faces":
        lip = straight_lip(cap, origins=[0, 1, 1])
    else:
        lip = straight_lip(cap, lift=1.5)
    loc = lip[0]
    fa = drop_straight_points(cap, lip)
    used = {int(v) for v in lip[4][fa].ravel()}
    # b4 has faces from both input faces (between fan faces 3 and 4), or lies off the line
    assert loc["b4"] in used
    if case == "two input faces":
        assert {loc[g] for g in LIP_CHAIN} - used == {loc[g] for g in LIP_CHAIN[1:4] + LIP_CHAIN[5:-1]}


# After random strokes on the shared bunny (2 mm gap, seed 4, step 446): the end of the gap crosses a fan of
# faces an earlier step left at X, and this step's points on that straight end, one on each fan edge, are fanned
# to X at a degree or less. Each point lies on an edge between two of the fan's faces (the step's roots), so the
# face a drop leaves has one of its new corners outside its root.
FAN_YS = (-30.0, -20.0, -10.0, 9.5, 10.0, 20.0, 30.0)  # the old fan's edges from X end at (100, y)


def test_points_this_step_made_on_a_straight_lip_across_roots_are_dropped():
    """The fan's points p0 .. p6, made by this step on the gap's straight end (x = 40), were kept when dropping
    one would give a new face a corner the step made outside its root: (X, p3, p4) stayed at 0.28 degrees. Now
    p2, p3 and p4 are dropped, as each of their neighbours keeps a face whose root holds its corners the step
    made (its home, which the record writes first). p1 and p5 stay: p0 and p6 would lose theirs, and the new
    face's root would not hold both its points. The faces left are (X, p0, p1), (X, p1, p5) and (X, p5, p6),
    their coordinates giving their corners back, and each point is first written in a face whose root holds
    it."""
    cap = 1e-3
    xy = {"X": (0.0, 0.0)}
    xy.update({f"q{j}": (100.0, y) for j, y in enumerate(FAN_YS)})
    xy.update({f"p{j}": (40.0, 0.4 * y) for j, y in enumerate(FAN_YS)})
    roots = [("X", f"q{j}", f"q{j + 1}") for j in range(len(FAN_YS) - 1)]
    tris = [(("X", f"p{j}", f"p{j + 1}"), j) for j in range(len(FAN_YS) - 1)]
    mesh = planar_local_mesh(xy, roots, tris, cap, changed=range(len(roots)), nv=24, nf=24)
    loc, rpos, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = mesh
    for j in range(len(FAN_YS)):
        lv_glob[loc[f"p{j}"]] = -1  # made by this step
    before = [reference_min_angle_sine(*lv_pos[lf_v[f]]) for f in range(len(tris))]
    assert min(before) < np.sin(np.radians(0.3))
    fa = drop_straight_points(cap, with_roots(mesh, roots))
    faces = {frozenset(lf_v[f].tolist()) for f in fa}
    left = (("X", "p0", "p1"), ("X", "p1", "p5"), ("X", "p5", "p6"))
    assert faces == {frozenset(loc[g] for g in t) for t in left}
    assert min(reference_min_angle_sine(*lv_pos[lf_v[f]]) for f in fa) > np.sin(np.radians(5.0))
    assert sum(planar_area(lv_pos[lf_v[f]]) for f in fa) == pytest.approx(
        sum(planar_area(lv_pos[lf_v[f]]) for f in range(len(tris))), rel=1e-12)
    for f in fa:
        np.testing.assert_allclose(lf_bary[f] @ rpos[lf_root[f]], lv_pos[lf_v[f]], rtol=0, atol=1e-15)
        assert planar_area(lv_pos[lf_v[f]]) > 0
    middle = next(f for f in fa if loc["p1"] in lf_v[f] and loc["p5"] in lf_v[f])
    assert lf_bary[middle].min() < -1e-3  # one of its points is extrapolated
    # each point left is inside the root of a face it keeps, and that face goes first
    order = np.array(fa, np.int64)
    kernels._homes_first(lf_v, lf_bary, lv_glob, order, len(order), cnt[0])
    seen = set()
    for f in order:
        for c in range(3):
            x = int(lf_v[f, c])
            if lv_glob[x] < 0 and x not in seen:
                assert lf_bary[f, c].min() >= -1e-12, f"p{[k for k, i in loc.items() if i == x]} first outside"
                seen.add(x)


@pytest.mark.parametrize("y", [0.5, 0.75])
def test_a_point_inside_a_strip_stays_where_a_drop_would_leave_more_slivers(y):
    """A point v an earlier step made inside a strip 100 by 1.5 snap caps (one input face, two roots), fanned to
    its corners, with a face beyond each end. At y = 0.5 the fan has one face under 1 degree (0.57 degrees at
    A); the strip's best triangulation has its smallest angle larger (0.86 degrees) but two such faces, so v
    stays (it was dropped before the count was compared: after random strokes on the shared spot, seed 0, step
    19, such drops left three faces under 1 degree where two had been). At y = 0.75 both give two at 0.86
    degrees, and v stays."""
    cap = 1e-3
    xy = {"A": (0.0, 0.0), "B": (100.0, 0.0), "C": (100.0, 1.5), "D": (0.0, 1.5), "v": (50.0, y),
          "E": (110.0, 0.75), "F": (-10.0, 0.75)}
    roots = [("A", "B", "C"), ("A", "C", "D"), ("B", "E", "C"), ("D", "F", "A")]
    tris = [(("v", "A", "B"), 0), (("v", "B", "C"), 0), (("v", "C", "D"), 1), (("v", "D", "A"), 1),
            (("B", "E", "C"), 2), (("D", "F", "A"), 3)]  # each corner keeps two faces after a drop
    mesh = planar_local_mesh(xy, roots, tris, cap, changed=range(len(roots)), nv=16, nf=16)
    loc, lv_pos, lv_glob, lf_v = mesh[0], mesh[2], mesh[3], mesh[4]
    lv_glob[loc["v"]] = 100 + loc["v"]  # made by an earlier step
    thin = sum(reference_min_angle_sine(*lv_pos[lf_v[f]]) < kernels._SIN_1DEG for f in range(4))
    assert thin == (1 if y == 0.5 else 2)
    fa = drop_straight_points(cap, with_roots(mesh, roots))
    assert sorted(fa.tolist()) == list(range(len(tris)))


# After random strokes on the shared bunny (2 mm gap): the gap's side runs from A to B; X, a point inside the
# tissue, lies 0.1 snap caps from it, so the cap (A, B, X) has under 1 degree at A and B. Nothing lies across AB.
SHAVE_XY = {"A": (0.0, 0.0), "B": (12.0, 0.0), "X": (5.0, 0.1), "C": (12.0, 6.0), "D": (0.0, 6.0)}
SHAVE_TRIS = [(("A", "B", "X"), 0), (("B", "C", "X"), 1), (("C", "D", "X"), 2), (("D", "A", "X"), 3)]


#: _shave_caps' last arguments beside a gap: not fresh only, no lips
NO_LIPS = (False, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(1, np.int64))


def shave(cap, xy=SHAVE_XY, tris=SHAVE_TRIS):
    from lacero_server.tear import kernels
    loc, roots, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = \
        planar_local_mesh(xy, [t for t, _ in tris], tris, cap, changed=())
    lv_glob[:] = -1  # made by the step: every face at them is local
    box = np.array([[0.0, 1.0, 0.0, -1.0 * cap, 1.0 * cap]])  # the gap's slab below AB (unused here)
    kernels._shave_caps(np.zeros((1, 3)), np.zeros((1, 3), np.int32), np.zeros(0, np.int32), np.zeros(0, np.int32),
                        lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt, box[:, :4], box, 1, np.full(3, -1.0),
                        np.full(3, 1.0), 3 * cap, cap, *NO_LIPS)
    return loc, lv_pos, lf_v, lf_alive, lf_changed, cnt


def test_a_cap_on_the_gaps_side_with_its_apex_inside_the_tissue_goes_with_the_gap():
    from lacero_server.tear import kernels
    cap = 1e-3
    loc, lv_pos, lf_v, lf_alive, lf_changed, cnt = shave(cap)
    assert reference_min_angle_sine(*np.column_stack([np.array([SHAVE_XY[g] for g in "ABX"]) * cap,
                                                      np.zeros(3)])) < kernels._SIN_1DEG
    assert not lf_alive[0] and lf_changed[0]
    assert lf_alive[1:4].all() and not lf_changed[1:4].any()  # the others stay as they were
    # X now lies on the tissue's boundary, between A and B: one boundary loop A -> B -> C -> D -> A becomes
    # A -> X -> B ... with X at the notch
    _, count = edge_counts(lf_v[1:4])
    boundary = {frozenset(e) for e, c in zip(*np.unique(np.sort(lf_v[1:4][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2),
                                                                 axis=1), axis=0, return_counts=True)) if c == 1}
    assert frozenset((loc["A"], loc["X"])) in boundary and frozenset((loc["X"], loc["B"])) in boundary
    assert count.max() <= 2


def manifold_fans(lf_v, faces):
    """Per vertex of ``faces``, how many fans (faces joined across the edges at it they share) it has."""
    out = {}
    for x in {int(v) for v in lf_v[faces].ravel()}:
        at = [f for f in faces if x in lf_v[f]]
        fan = {f: f for f in at}

        def find(f):
            while fan[f] != f:
                f = fan[f]
            return f
        for f in at:
            for g in at:
                if f < g and len(set(lf_v[f]) & set(lf_v[g])) == 2:
                    fan[find(g)] = find(f)
        out[x] = len({find(f) for f in at})
    return out


@pytest.mark.parametrize("case", ["ear", "pinch"])
def test_a_cap_whose_apex_lies_on_a_boundary_goes_and_leaves_no_two_boundaries_touching(case):
    """The apex X on a boundary too: beside it ("ear": XA has nothing across, so A is the tip of a spike the cap
    is), or away from the cap ("pinch": X's faces meet it from two sides of a notch between E and F, the gap's
    rim passing within a snap of an older hole's). The cap goes either way; in the pinch X gets a second vertex,
    at the same place, for one of the two fans left, so that every vertex keeps one fan of faces."""
    cap = 1e-3
    xy = dict(SHAVE_XY)
    if case == "ear":
        tris = SHAVE_TRIS[:3]
    else:
        xy.update(E=(8.0, 8.0), F=(3.0, 8.0))
        tris = SHAVE_TRIS[:2] + [(("C", "E", "X"), 2), (("D", "A", "X"), 3), (("F", "D", "X"), 4)]
    loc, lv_pos, lf_v, lf_alive, lf_changed, cnt = shave(cap, xy, tris)
    assert not lf_alive[0] and lf_changed[0]
    left = np.flatnonzero(lf_alive[:cnt[1]])
    assert len(left) == len(tris) - 1
    assert set(manifold_fans(lf_v, left).values()) == {1}
    _, count = edge_counts(lf_v[left])
    assert count.max() <= 2
    if case == "ear":
        assert cnt[0] == len(xy) and not lf_changed[1:3].any()  # A is left with no face; no vertex added
    else:
        assert cnt[0] == len(xy) + 1
        y = cnt[0] - 1
        np.testing.assert_array_equal(lv_pos[y], lv_pos[loc["X"]])
        at_x = {int(f) for f in left if loc["X"] in lf_v[f]}
        at_y = {int(f) for f in left if y in lf_v[f]}
        assert len(at_x) == len(at_y) == 2 and at_x | at_y == set(left.tolist())


@pytest.mark.parametrize("closed", [True, False])
def test_a_cap_whose_apex_has_faces_the_step_does_not_see_goes_only_where_its_fan_is_closed(closed):
    """X an existing vertex off the gap's slab (not all its faces are local): face CDX is only in the tissue, met
    by the query box but not copied. The cap goes where every edge at X has two faces, counted over the local
    faces and those; with DAX gone too, X lies on a boundary away from the cap, and the step cannot tell its
    fans apart, so the cap stays."""
    from lacero_server.tear import kernels
    cap = 1e-3
    tris = [SHAVE_TRIS[0], SHAVE_TRIS[1]] + ([(SHAVE_TRIS[3][0], 2)] if closed else [])
    loc, _, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = \
        planar_local_mesh(SHAVE_XY, [t for t, _ in tris], tris, cap, changed=())
    vertex_pos = lv_pos[:len(SHAVE_XY)].copy()
    face_vert = np.array([[loc[g] for g in t] for t, _ in tris] + [[loc[g] for g in SHAVE_TRIS[2][0]]], np.int32)
    queried = np.arange(len(face_vert), dtype=np.int32)
    cand = queried[:-1]  # CDX is not local
    box = np.array([[0.0, 1.0, 0.0, -1.0 * cap, 1.0 * cap]])  # the slab y in [-2, 0] snap caps: X (y = 0.1) is off it
    assert not kernels._all_faces_local(lv_pos, lv_glob, loc["X"], box[:, :4], box, 1, np.full(3, -1.0),
                                        np.full(3, 1.0), 0.0)
    kernels._shave_caps(vertex_pos, face_vert, queried, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt,
                        box[:, :4], box, 1, np.full(3, -1.0), np.full(3, 1.0), 0.0, cap, *NO_LIPS)
    assert lf_alive[0] != closed and lf_changed[0] == closed
    assert lf_alive[1:len(tris)].all() and not lf_changed[1:].any() and cnt[0] == len(SHAVE_XY)


@pytest.mark.parametrize("held", [False, True])
def test_a_cap_takes_the_shred_that_hangs_by_it(held):
    """After random strokes on spot (2 mm gap, seeds 87 and 92): the cap (A, B, X) lies on the gap's side, and
    the face across its short edge XB, (X, B, C), has nothing across its other two edges: a strip between the
    gap and an older hole that hangs by the cap alone (the tissue goes on at A only through a vertex, face
    (A, D, E)). Taking the cap would leave it afloat, so it goes too. Where a face the step does not see lies
    across BC ("held"), the strip is no shred and both stay."""
    from lacero_server.tear import kernels
    cap = 1e-3
    xy = {"A": (0.0, 0.0), "B": (12.0, 0.0), "X": (5.0, 0.1), "C": (9.0, 0.4), "D": (-6.0, 3.0), "E": (-6.0, -3.0),
          "F": (10.0, -3.0)}
    tris = [(("A", "B", "X"), 0), (("X", "B", "C"), 1), (("A", "D", "E"), 2)]
    loc, _, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = \
        planar_local_mesh(xy, [t for t, _ in tris], tris, cap, changed=())
    lv_glob[loc["X"]] = -1  # made by the step: every face at it is local
    assert kernels._sin_min_angle(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG
    vertex_pos = lv_pos[:len(xy)].copy()
    face_vert = np.array([[loc[g] for g in t] for t, _ in tris] + ([[loc["C"], loc["B"], loc["F"]]] if held else []),
                         np.int32)
    queried = np.arange(len(face_vert), dtype=np.int32)
    cand = queried[:len(tris)]
    box = np.array([[0.0, 1.0, 0.0, -1.5 * cap, 1.0 * cap]])  # the slab y in [-2.5, -0.5] snap caps
    assert not any(kernels._all_faces_local(lv_pos, lv_glob, loc[g], box[:, :4], box, 1, np.full(3, -1.0),
                                            np.full(3, 1.0), 0.0) for g in "ABC")
    kernels._shave_caps(vertex_pos, face_vert, queried, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt,
                        box[:, :4], box, 1, np.full(3, -1.0), np.full(3, 1.0), 0.0, cap, *NO_LIPS)
    assert list(lf_alive[:3]) == [held, held, True] and list(lf_changed[:3]) == [not held, not held, False]
    assert cnt[0] == len(xy) and cnt[1] == len(tris)


@pytest.mark.parametrize("case", ["made here", "beyond a snap cap", "older apex", "cap not written", "lip", "tip"])
def test_a_width_0_tear_shaves_only_a_cap_it_wrote_whose_apex_it_made_within_a_snap_cap(case):
    """Width 0 (no box; the cut's plane passes through X): the cap (A, B, X) lies between the cut, which ends at
    X, and an older lip AB (as on the creased box, seed 233). The tear shaves it where X, a point the step made,
    lies within a snap cap of AB and the step wrote the cap; not where X lies 1.05 snap caps off, nor where X is
    an older vertex or the cap a face the step did not change (an input face on the tissue's edge, say). Where
    X is a lip point and the shave splits it into two (the faces left at X form two fans, the cut's lips between
    them), the new vertex is a lip point with X's direction; where X is the cut's tip, no lip point ("tip"), X and
    the new vertex both become lip points, each directed away from the other's side of the plane."""
    from lacero_server.tear import kernels
    cap = 1e-3
    xy = dict(SHAVE_XY)
    xy.update(B=(300.0, 0.0), C=(300.0, 6.0), X=(150.0, 1.05 if case == "beyond a snap cap" else 0.95))
    tris = SHAVE_TRIS
    if case in ("lip", "tip"):  # X on the cut too: the cut's two lips end at X, from E and F (one per side)
        xy.update(E=(150.0, 6.0), F=(150.0, 6.0))
        tris = [SHAVE_TRIS[0], (("B", "C", "X"), 1), (("C", "E", "X"), 2), (("F", "D", "X"), 2),
                (("D", "A", "X"), 3)]
    loc, _, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt = \
        planar_local_mesh(xy, [t for t, _ in tris], tris, cap, changed=() if case == "cap not written" else (0,))
    lv_glob[:] = -1  # made by the step: every face at them is local
    if case == "older apex":
        lv_glob[loc["X"]] = 7
    assert kernels._sin_min_angle(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG
    plane = np.array([[1.0, 0.0, 0.0, 150.0 * cap]])  # x = 150 snap caps, through X
    lip_v = np.full(8, -1, np.int64)
    lip_dir = np.zeros((8, 3))
    nlip = np.zeros(1, np.int64)
    if case == "lip":
        lip_v[:3] = loc["X"], loc["E"], loc["F"]
        lip_dir[:3] = (1.0, 0.0, 0.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)
        nlip[0] = 3
    everywhere = np.full(3, -1.0), np.full(3, 1.0)
    if case == "older apex":
        everywhere = np.full(3, -1.0), np.full(3, -0.5)  # X outside the query box: its faces are not all local
    kernels._shave_caps(np.zeros((1, 3)), np.zeros((1, 3), np.int32), np.zeros(0, np.int32), np.zeros(0, np.int32),
                        lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt, plane, np.zeros((0, 5)), 0, *everywhere,
                        3 * cap, cap, True, lip_v, lip_dir, nlip)
    shaved = case in ("made here", "lip", "tip")
    assert lf_alive[0] != shaved and (lf_changed[0] == shaved or case != "cap not written")
    left = np.flatnonzero(lf_alive[:cnt[1]])
    assert len(left) == len(tris) - shaved
    assert set(manifold_fans(lf_v, left).values()) == {1}
    if case == "lip":
        y = cnt[0] - 1  # X's fans: (B, C, X) with (C, E, X), and (F, D, X) with (D, A, X)
        assert y == len(xy) and nlip[0] == 4 and lip_v[3] == y
        np.testing.assert_array_equal(lv_pos[y], lv_pos[loc["X"]])
        np.testing.assert_array_equal(lip_dir[3], lip_dir[list(lip_v[:3]).index(loc["X"])])
    elif case == "tip":
        y = cnt[0] - 1
        assert y == len(xy) and nlip[0] == 2 and set(lip_v[:2]) == {loc["X"], y}
        for v, d in zip(lip_v[:2], lip_dir[:2]):
            fan = [f for f in left if v in lf_v[f]]
            side = np.sign(sum(lv_pos[lf_v[f], 0].sum() - 3 * 150.0 * cap for f in fan))
            np.testing.assert_array_equal(d, (side, 0.0, 0.0))
        assert lip_dir[0, 0] == -lip_dir[1, 0]
    else:
        assert cnt[0] == len(xy) and nlip[0] == 0


@pytest.mark.parametrize("case", ["apex beyond a snap cap", "long edge inside"])
def test_a_cap_is_not_shaved_where_that_would_reach_too_far(case):
    cap = 1e-3
    xy, tris = dict(SHAVE_XY), list(SHAVE_TRIS)
    if case == "apex beyond a snap cap":
        xy.update(B=(300.0, 0.0), C=(300.0, 6.0), X=(150.0, 1.15))  # 0.44 degrees at A, 1.15 snap caps off AB
    else:
        xy["E"] = (6.0, -6.0)
        tris = tris + [(("B", "A", "E"), 4)]  # a face across AB: nothing to shave
    loc, lv_pos, lf_v, lf_alive, lf_changed, cnt = shave(cap, xy, tris)
    from lacero_server.tear import kernels
    assert kernels._sin_min_angle(*lv_pos[lf_v[0]]) < kernels._SIN_1DEG  # a cap all the same
    assert lf_alive[:len(tris)].all() and not lf_changed.any()


@pytest.mark.parametrize("seed", range(3))
def test_blade_segment_matches_rotating_the_blade_by_the_quaternion(seed):
    """blade_segment writes out R(q)'s second column; quat_rotate is the obvious rotation it must agree with,
    for unit and non-unit quaternions (normalised first) far from and near the identity."""
    from lacero_server.tear.blade import blade_segment, quat_rotate

    rng = np.random.default_rng(seed)
    for _ in range(200):
        q = rng.normal(size=4) * 10.0 ** rng.uniform(-6, 6)
        p, length = rng.normal(size=3), rng.uniform(0.01, 2.0)
        tip, end = blade_segment(tuple(p), tuple(q), length)
        want = np.asarray(quat_rotate(q / np.linalg.norm(q), (0.0, length, 0.0)))
        assert np.array_equal(tip, p)
        np.testing.assert_allclose(end - p, want, rtol=0, atol=1e-12 * length)
        assert abs(np.linalg.norm(end - p) - length) <= 1e-12 * length
