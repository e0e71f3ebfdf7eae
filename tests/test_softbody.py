"""Soft body: each fast kernel against its slow twin in softbody/reference.py, the particle map through tears,
and what a session relies on (grab, release, probe, parameters). Meshes built in code, and the shared models
when they are present."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lacero_server.mesh.default_tissue import slab
from lacero_server.mesh.io import load_mesh
from lacero_server.mesh.tissue import TissueMesh
from lacero_server.softbody import kernels
from lacero_server.softbody.body import PhysicsParams, SoftBody
from lacero_server.softbody.particles import decompose, referenced_vertices
from lacero_server.softbody.reference import (coupling_pairs_reference, decompose_reference,
                                              physics_step_reference, tear_update_reference, weights_reference)
from lacero_server.tear.engine import BladeSample, TearEngine
from meshcheck import shared_model

DT = 1.0 / 90.0
SLAB_D = 0.01  # particle range on the slab in most tests: 10 mm, about three vertex spacings


# -- driving a tissue the way a session does -------------------------------------------------------------------


def slab_mesh() -> TissueMesh:
    pos, faces = slab()
    return TissueMesh(pos, faces)


def shared_mesh(name: str) -> TissueMesh:
    return load_mesh(shared_model(name)).mesh


class Tissue:
    """A mesh, its soft body and its tear engine, driven like a session: ``cut`` tears one blade step and
    updates the particle map, ``run`` steps the physics and keeps the engine's grid slack."""

    def __init__(self, mesh: TissueMesh, d: float | None = None, width: float = 0.0, **params):
        self.mesh = mesh
        self.soft = SoftBody(mesh, PhysicsParams(d=d, **params))
        self.engine = TearEngine(mesh, width=width)
        self.steps: list[tuple] = []  # (StepResult, swept quad (4, 3)) of every step that changed the mesh
        self._prev: dict = {}

    def cut(self, tip, end, key="c", before_update=None):
        tip, end = np.asarray(tip, np.float64), np.asarray(end, np.float64)
        r = self.engine.step(BladeSample(tip, end, True), key=key)
        prev = self._prev.get(key)
        self._prev[key] = (tip, end)
        if r.record.is_empty:
            return r
        n, d = r.plane[:3], r.plane[3]
        quad = np.array([prev[0], prev[1], end - (n @ end - d) * n, tip - (n @ tip - d) * n])
        if before_update is not None:
            before_update(r)
        self.soft.after_tear(r)
        self.steps.append((r, quad))
        return r

    def end_stroke(self, key="c"):
        self.engine.end_stroke(key)
        self._prev.pop(key, None)

    def stroke(self, samples, key="c", before_update=None, between=None):
        for tip, end in samples:
            self.cut(tip, end, key, before_update)
            if between is not None:
                between()
        self.end_stroke(key)

    def run(self, steps: int, tools=None, spheres=None, dt=DT) -> float:
        vmax = 0.0
        for _ in range(steps):
            vmax = self.soft.step(dt, tools or {}, spheres)
            self.engine.grid_slack = self.soft.drift
            if self.soft.drift > 0.5 * self.engine.grid.cell:
                self.engine.rebuild_grid()
                self.soft.mark_grid()
        return vmax

    def drawn(self) -> np.ndarray:
        m = self.mesh
        return np.flatnonzero(referenced_vertices(m.face_vert, m.face_alive, m.vertex_count) > 0)


def straight_slab_cut(t: Tissue, x0=-0.03, x1=0.03, y=0.0003, step=0.0015):
    """A width-0 cut through the whole slab along x at ``y`` (a vertical blade from below the bottom)."""
    for x in np.arange(x0, x1 + 1e-9, step):
        tip = np.array([x, y, -0.019])
        t.cut(tip, tip + np.array([0.0, 0.0, 0.03]))
    t.end_stroke()


def random_slab_strokes(rng, count, step=0.0015):
    """Wandering strokes of a leaning blade through the slab: lists of (tip, end)."""
    strokes = []
    for _ in range(count):
        xy = rng.uniform((-0.04, -0.025), (0.04, 0.025))
        heading = rng.uniform(0, 2 * np.pi)
        lean = np.append(rng.uniform(-0.008, 0.008, 2), 0.03)
        samples = []
        for _ in range(int(rng.integers(6, 16))):
            tip = np.array([xy[0], xy[1], -0.019])
            samples.append((tip, tip + lean))
            heading += rng.normal(0.0, 0.25)
            xy = xy + step * np.array([math.cos(heading), math.sin(heading)])
        strokes.append(samples)
    return strokes


def random_mesh_strokes(mesh: TissueMesh, rng, count, step_frac=0.003):
    """Wandering strokes of a blade standing along +y from the middle of the model up through its top."""
    p = mesh.vertex_pos[: mesh.vertex_count]
    lo, hi = p.min(0), p.max(0)
    c, ext = (lo + hi) / 2, float((hi - lo).max())
    strokes = []
    for _ in range(count):
        xz = np.array([c[0], c[2]]) + rng.uniform(-0.2, 0.2, 2) * ext
        heading = rng.uniform(0, 2 * np.pi)
        samples = []
        for _ in range(int(rng.integers(6, 16))):
            tip = np.array([xz[0], c[1] - 0.1 * ext, xz[1]])
            samples.append((tip, tip + np.array([0.0, ext, 0.0])))
            heading += rng.normal(0.0, 0.25)
            xz = xz + step_frac * ext * np.array([math.cos(heading), math.sin(heading)])
        strokes.append(samples)
    return strokes


def straight_slab_stroke(rng, step=0.0015):
    """One straight stroke of a leaning blade through the slab, in a random direction: a list of (tip, end)."""
    xy = rng.uniform((-0.03, -0.02), (0.03, 0.02))
    heading = rng.uniform(0, 2 * np.pi)
    lean = np.append(rng.uniform(-0.008, 0.008, 2), 0.03)
    way = step * np.array([math.cos(heading), math.sin(heading)])
    tips = [np.array([*(xy + i * way), -0.019]) for i in range(int(rng.integers(8, 20)))]
    return [(tip, tip + lean) for tip in tips]


def straight_mesh_stroke(mesh: TissueMesh, rng, step_frac=0.003):
    """One straight stroke of a blade standing along +y from the middle of the model up through its top."""
    p = mesh.vertex_pos[: mesh.vertex_count]
    lo, hi = p.min(0), p.max(0)
    c, ext = (lo + hi) / 2, float((hi - lo).max())
    xz = np.array([c[0], c[2]]) + rng.uniform(-0.15, 0.15, 2) * ext
    heading = rng.uniform(0, 2 * np.pi)
    way = step_frac * ext * np.array([math.cos(heading), math.sin(heading)])
    count = int(rng.integers(8, 20))
    tips = [np.array([xz[0] + i * way[0], c[1] - 0.1 * ext, xz[1] + i * way[1]]) for i in range(count)]
    return [(tip, tip + np.array([0.0, ext, 0.0])) for tip in tips]


# -- views of the particle map ---------------------------------------------------------------------------------


def memberships(soft: SoftBody, raw=False) -> dict[int, dict[int, float]]:
    """{vertex: {particle: weight}} of every vertex slot in use, in table column order."""
    n = soft.mesh.vertex_count
    parts, weights = soft.vm_part[:n].tolist(), (soft.vm_raw if raw else soft.vm_w)[:n].tolist()
    return {v: dict(zip(parts[v][:k], weights[v][:k])) for v, k in enumerate(soft.vm_n[:n].tolist())}


def assert_particle_map_sound(soft: SoftBody):
    """No particle is empty, a retired one holds no vertex, every drawn vertex has a particle and weights
    that sum to 1, a vertex no live face references has none, and the counts and references are right."""
    m = soft.mesh
    n = m.vertex_count
    ref = referenced_vertices(m.face_vert, m.face_alive, n)
    assert np.array_equal(soft.ref[:n], ref), "the body's live references disagree with the mesh"
    vn = soft.vm_n[:n]
    assert vn.max() <= soft.vm_part.shape[1]
    assert (vn[ref > 0] >= 1).all(), f"drawn vertices with no particle: {np.flatnonzero((ref > 0) & (vn == 0))}"
    assert (vn[ref == 0] == 0).all(), "a vertex no live face references still belongs to a particle"
    alive = soft.p_alive[: soft.p_high]
    for v in np.flatnonzero(vn):
        parts = soft.vm_part[v, : vn[v]]
        w = soft.vm_w[v, : vn[v]]
        assert len(set(parts.tolist())) == len(parts), f"vertex {v} lists a particle twice"
        assert ((parts >= 0) & (parts < soft.p_high)).all() and alive[parts].all(), \
            f"vertex {v} belongs to a retired particle"
        assert (w > 0).all() and abs(w.sum() - 1.0) <= 1e-12, f"weights of vertex {v}: {w}"
    members = soft.members()
    assert set(members) == set(np.flatnonzero(alive).tolist())
    for p, vs in members.items():
        assert len(vs) >= 1, f"particle {p} is empty"
        assert soft.p_count[p] == len(vs), f"particle {p} counts {soft.p_count[p]} members, has {len(vs)}"


def in_hull_2d(points, corners, margin=1e-9):
    """Points (k, 2) strictly inside the convex hull of 4 corners (the union of the triangles they span)."""
    inside = np.zeros(len(points), bool)
    for tri in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
        a, b, c = corners[list(tri)]
        m = np.array([b - a, c - a]).T
        if abs(np.linalg.det(m)) <= 1e-30:
            continue
        lam = np.linalg.solve(m, (points - a).T).T
        inside |= (lam[:, 0] > margin) & (lam[:, 1] > margin) & (lam.sum(axis=1) < 1 - margin)
    return inside


def members_across(soft: SoftBody, plane, quad, eps):
    """(particle, u, v) for members u, v of one particle strictly on opposite sides of ``plane`` (by more
    than ``eps``) whose segment crosses it inside the swept quad."""
    pos = soft.mesh.vertex_pos
    n, d = plane[:3], plane[3]
    e1 = quad[1] - quad[0]
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    corners = np.stack([(quad - quad[0]) @ e1, (quad - quad[0]) @ e2], axis=1)
    lo, hi = quad.min(0), quad.max(0)
    bad = []
    for p, vs in soft.members().items():
        s = pos[vs] @ n - d
        plus, minus = vs[s > eps], vs[s < -eps]
        if not len(plus) or not len(minus):
            continue
        sp, sm = (pos[plus] @ n - d)[:, None], (pos[minus] @ n - d)[None, :]
        t = sp / (sp - sm)
        x = pos[plus][:, None, :] + t[..., None] * (pos[minus][None, :, :] - pos[plus][:, None, :])
        x = x.reshape(-1, 3)
        near = np.all((x >= lo - 1e-9) & (x <= hi + 1e-9), axis=1)
        if not near.any():
            continue
        xy = np.stack([(x - quad[0]) @ e1, (x - quad[0]) @ e2], axis=1)
        hit = near & in_hull_2d(xy, corners)
        for k in np.flatnonzero(hit):
            bad.append((p, int(plus[k // len(minus)]), int(minus[k % len(minus)])))
    return bad


def lip_pairs(mesh: TissueMesh, r) -> list[tuple[int, int]]:
    """The two coincident copies of each lip vertex of a step: same position, opposite lip directions."""
    pairs = []
    slots, dirs = r.lip_slots, r.lip_dirs
    for i in range(len(slots)):
        for j in range(i + 1, len(slots)):
            if np.array_equal(mesh.vertex_pos[slots[i]], mesh.vertex_pos[slots[j]]) and dirs[i] @ dirs[j] < 0:
                pairs.append((int(slots[i]), int(slots[j])))
    return pairs


# -- 1. decomposition ------------------------------------------------------------------------------------------


def assert_decomposition_matches_reference(pos, use, d):
    dec = decompose(pos, use, d)
    seeds, members, centroids = decompose_reference(pos, use, d)
    assert np.array_equal(dec.seeds, seeds)
    got = dec.members()
    assert len(got) == len(members)
    for p in range(len(members)):
        assert np.array_equal(got[p], members[p]), f"particle {p} members differ"
    assert np.abs(dec.centroid - centroids).max() <= 1e-12
    assert np.array_equal(dec.count, [len(m) for m in members])
    expect = weights_reference(pos, members, centroids, d)
    for v in range(len(pos)):
        k = dec.vm_n[v]
        got_w = dict(zip(dec.vm_part[v, :k].tolist(), dec.vm_w[v, :k].tolist()))
        want = expect.get(v, {})
        assert got_w.keys() == want.keys(), f"vertex {v} belongs to {sorted(got_w)}, expected {sorted(want)}"
        for p, w in want.items():
            assert got_w[p] == pytest.approx(w, rel=1e-12, abs=1e-15)
    # the rules themselves: every used vertex in a particle, every member within d of its seed, weights sum to 1
    assert (dec.vm_n[use] >= 1).all() and (dec.vm_n[~use] == 0).all()
    for s, m in zip(dec.seeds, got):
        assert use[m].all() and (np.linalg.norm(pos[m] - pos[s], axis=1) <= d).all()
    w_sum = np.array([dec.vm_w[v, : dec.vm_n[v]].sum() for v in np.flatnonzero(use)])
    assert np.abs(w_sum - 1.0).max() <= 1e-12
    return dec


@pytest.mark.parametrize("d", [0.004, 0.01, 0.025])
def test_decomposition_matches_reference_on_slab(d):
    pos, faces = slab()
    use = np.zeros(len(pos), bool)
    use[np.unique(faces)] = True
    assert_decomposition_matches_reference(pos, use, d)


@pytest.mark.parametrize("d", [0.05, 0.1, 0.3])
def test_decomposition_matches_reference_on_random_points(d):
    rng = np.random.default_rng(7)
    pos = rng.uniform(-0.5, 0.5, (1500, 3)) * np.array([1.0, 0.6, 0.3])
    pos[::7] = pos[::7] + 12.3  # a far cluster, to check the hashed grid away from the origin
    use = rng.random(len(pos)) < 0.85
    assert_decomposition_matches_reference(pos, use, d)


@pytest.mark.parametrize("name,ds", [("bunny_3365.obj", [0.05, 0.1, 0.2]), ("spot.obj", [0.1, 0.229])])
def test_decomposition_matches_reference_on_shared_models(name, ds):
    mesh = shared_mesh(name)
    n = mesh.vertex_count
    use = referenced_vertices(mesh.face_vert, mesh.face_alive, n) > 0
    for d in ds:
        assert_decomposition_matches_reference(mesh.vertex_pos[:n], use, d)


def test_bunny_at_paper_range_has_the_papers_particle_count():
    mesh = shared_mesh("bunny_3365.obj")
    n = mesh.vertex_count
    use = referenced_vertices(mesh.face_vert, mesh.face_alive, n) > 0
    seeds, _, _ = decompose_reference(mesh.vertex_pos[:n], use, 0.1)
    count = SoftBody(mesh, PhysicsParams(d=0.1)).particle_count
    assert abs(count - 78) <= 0.1 * 78
    assert count == len(seeds)


def test_decompose_refuses_a_bad_range():
    pos, faces = slab()
    for d in (0.0, -0.01, math.nan, math.inf):
        with pytest.raises(ValueError, match="particle range d"):
            decompose(pos, np.ones(len(pos), bool), d)


# -- 2. coupling pairs -----------------------------------------------------------------------------------------


def assert_body_pairs_match_reference(soft: SoftBody):
    pairs = [tuple(int(x) for x in row) for row in soft.pairs]
    assert len(pairs) == len(set(pairs)), "a coupling pair is listed twice"
    assert all(a < b for a, b in pairs)
    expect = coupling_pairs_reference({v: list(ws) for v, ws in memberships(soft).items()})
    assert set(pairs) == expect
    diff = soft.p_rest[soft.pairs[:, 0]] - soft.p_rest[soft.pairs[:, 1]]
    assert np.array_equal(soft.pair_len, np.sqrt((diff * diff).sum(axis=1)))


def test_coupling_pairs_kernel_matches_reference():
    pos, faces = slab()
    dec = decompose(pos, np.ones(len(pos), bool), SLAB_D)
    mem = {v: dec.vm_part[v, : dec.vm_n[v]].tolist() for v in range(len(pos))}
    expect = coupling_pairs_reference(mem)
    verts = np.arange(len(pos), dtype=np.int64)
    npart = dec.particle_count
    pairs, length = np.empty((4 * len(expect), 2), np.int64), np.empty(4 * len(expect))

    def as_set(k):
        got = [tuple(r) for r in pairs[:k].tolist()]
        assert len(got) == len(set(got)), "a pair is listed twice"
        diff = dec.centroid[pairs[:k, 0]] - dec.centroid[pairs[:k, 1]]
        assert np.allclose(length[:k], np.linalg.norm(diff, axis=1), rtol=1e-14, atol=0)
        return set(got)

    k = kernels.update_pairs(pairs, length, 0, np.ones(npart, np.bool_), dec.vm_part, dec.vm_n, verts,
                             dec.centroid)
    assert as_set(k) == expect
    # only the pairs of flagged particles, from nothing ...
    only = np.random.default_rng(3).random(npart) < 0.2
    k2 = kernels.update_pairs(pairs, length, 0, only, dec.vm_part, dec.vm_n, verts, dec.centroid)
    assert as_set(k2) == {(a, b) for a, b in expect if only[a] or only[b]}
    # ... and over the full set, from the flagged particles' members: the same full set again
    k = kernels.update_pairs(pairs, length, 0, np.ones(npart, np.bool_), dec.vm_part, dec.vm_n, verts,
                             dec.centroid)
    touched = np.array([v for v in verts if only[dec.vm_part[v, : dec.vm_n[v]]].any()], np.int64)
    assert 0 < len(touched) < len(verts)
    k = kernels.update_pairs(pairs, length, k, only, dec.vm_part, dec.vm_n, touched, dec.centroid)
    assert as_set(k) == expect
    # a full buffer is reported, not overrun
    small = np.empty((len(expect) - 1, 2), np.int64)
    assert kernels.update_pairs(small, np.empty(len(small)), 0, np.ones(npart, np.bool_), dec.vm_part,
                                dec.vm_n, verts, dec.centroid) == -1


@pytest.mark.parametrize("width", [0.0, 0.002])
def test_body_pairs_match_reference_fresh_and_after_tears(width):
    t = Tissue(slab_mesh(), d=SLAB_D, width=width)
    assert_body_pairs_match_reference(t.soft)
    for samples in random_slab_strokes(np.random.default_rng(11), 4):
        t.stroke(samples)
        assert_body_pairs_match_reference(t.soft)
    assert len(t.steps) > 10


# -- 3. physics step -------------------------------------------------------------------------------------------


def test_physics_step_matches_reference():
    t = Tissue(slab_mesh(), d=SLAB_D)
    soft, mesh = t.soft, t.mesh
    straight_slab_cut(t, -0.02, 0.02)  # a cut, so some particles are new ones and some vertices lips
    grip = np.array([0.01, 0.012, 0.0])
    assert soft.grab("g", grip, 0.003) >= 0
    sphere = np.array([[-0.01, -0.01, 0.004 - 0.002, 0.004]])  # 2 mm into the top
    hi = soft.p_high
    for i in range(30):
        tool = grip + np.array([0.0, 0.0, 0.0004 * i])
        p_pos, p_vel, drawn_pos = soft.p_pos[:hi].copy(), soft.p_vel[:hi].copy(), mesh.vertex_pos.copy()
        vmax = soft.step(DT, {"g": tool}, sphere)
        assert soft.p_kin[:hi].sum() >= 1
        p = soft.params
        drawn = t.drawn()
        weights = {int(v): {int(soft.vm_part[v, k]): float(soft.vm_w[v, k]) for k in range(soft.vm_n[v])}
                   for v in drawn}
        x, v, verts = physics_step_reference(
            DT, p.stiffness, p.damping, p.coupling, p.iterations, soft.p_rest[:hi], p_pos, p_vel,
            soft.p_alive[:hi], soft.p_kin[:hi], soft.p_target[:hi], [tuple(r) for r in soft.pairs.tolist()],
            soft.pair_len, sphere, soft.rest_v, weights, drawn_pos)
        alive = soft.alive_particles()
        assert np.abs(soft.p_pos[alive] - x[alive]).max() <= 1e-12
        assert np.abs(soft.p_vel[alive] - v[alive]).max() <= 1e-12 / DT
        got = mesh.vertex_pos[drawn]
        assert np.abs(got - np.array([verts[int(u)] for u in drawn])).max() <= 1e-12
        assert vmax == pytest.approx(np.linalg.norm(v[alive], axis=1).max(), rel=1e-9)
    assert soft.max_displacement() > 0.003  # the step was exercised with real motion ...
    # ... and real contact: the surface rests against the sphere
    assert abs(np.linalg.norm(mesh.vertex_pos[t.drawn()] - sphere[0, :3], axis=1).min() - sphere[0, 3]) < 1e-4


# -- 4. the particle map through tears, against the reference ----------------------------------------------------


def map_state(soft: SoftBody, nvert: int) -> dict:
    """The reference's view of the body's particle map (vertex slots below ``nvert``)."""
    alive = soft.alive_particles()
    return dict(
        rest_v={v: soft.rest_v[v].copy() for v in range(nvert)},
        ref={v: int(soft.ref[v]) for v in range(nvert)},
        raw={v: ws for v, ws in memberships(soft, raw=True).items() if v < nvert},
        w={v: ws for v, ws in memberships(soft).items() if v < nvert},
        disp={int(p): soft.p_pos[p] - soft.p_rest[p] for p in alive},
        vel={int(p): soft.p_vel[p].copy() for p in alive},
        next_id=soft.p_high,
    )


def assert_map_matches(soft: SoftBody, before: dict, expect: dict):
    """The body's map equals the reference's up to the numbering of new particles; old particles keep theirs."""
    n = soft.mesh.vertex_count
    got_raw, got_w = memberships(soft, raw=True), memberships(soft)
    got_members: dict[int, set] = {}
    for v, ws in got_raw.items():
        for p in ws:
            got_members.setdefault(p, set()).add(v)
    want_members: dict[int, set] = {}
    for v, ws in expect["raw"].items():
        for p in ws:
            want_members.setdefault(p, set()).add(v)
    old = before["next_id"]
    # old particles: same ids, same members; the retired ones are the reference's
    for p in set(got_members) | set(want_members):
        if p < old:
            assert got_members.get(p) == want_members.get(p), f"particle {p}: members differ"
    assert {int(p) for p in before["disp"]} - set(soft.alive_particles().tolist()) == expect["retired"]

    # new particles: matched by their members, their weights and what they took from the particle they split from
    def signature(raw, members, p, disp, vel):
        return sorted(members[p]), [raw[v][p] for v in sorted(members[p])], disp, vel

    unmatched = [q for q in want_members if q >= old]
    to_ref = {p: p for p in got_members if p < old}
    for p in sorted(q for q in got_members if q >= old):
        m, w, d, vel = signature(got_raw, got_members, p, soft.p_pos[p] - soft.p_rest[p], soft.p_vel[p])
        for q in unmatched:
            m2, w2, d2, vel2 = signature(expect["raw"], want_members, q, expect["disp"][q], expect["vel"][q])
            if m == m2 and np.allclose(w, w2, rtol=1e-12, atol=0) and np.allclose(d, d2, rtol=0, atol=1e-12) \
                    and np.array_equal(vel, vel2):
                to_ref[p] = q
                unmatched.remove(q)
                break
        else:
            pytest.fail(f"new particle {p} (members {m}) has no match in the reference")
    assert not unmatched, f"the reference has new particles the body lacks: {unmatched}"
    assert set(soft.alive_particles().tolist()) == set(to_ref)

    def close(a, b):
        return abs(a - b) <= 1e-12 * abs(b) + 1e-15

    for v in range(n):
        e_raw, e_w = expect["raw"].get(v, {}), expect["w"].get(v, {})
        assert {to_ref[p] for p in got_raw[v]} == e_raw.keys(), \
            f"vertex {v}: particles {sorted(to_ref[p] for p in got_raw[v])} (renumbered) != {sorted(e_raw)}"
        for p, x in got_raw[v].items():
            q = to_ref[p]
            assert close(x, e_raw[q]) and close(got_w[v][p], e_w[q]), \
                f"vertex {v}, particle {p}: weight {x}, {got_w[v][p]} != {e_raw[q]}, {e_w[q]}"
    scale = soft.mesh.extent()
    held = [v for v in expect["rest_v"] if got_raw[v]]
    want_rest = np.array([expect["rest_v"][v] for v in held])
    assert np.abs(soft.rest_v[held] - want_rest).max() <= 1e-12 * scale, "rest positions of vertices differ"
    for p, q in to_ref.items():
        assert np.abs(soft.p_rest[p] - expect["p_rest"][q]).max() <= 1e-12 * scale
        assert np.abs(soft.p_pos[p] - (expect["p_rest"][q] + expect["disp"][q])).max() <= 1e-12 * scale
        assert np.array_equal(soft.p_vel[p], expect["vel"][q])
        assert soft.p_count[p] == len(got_members[p])


def run_against_reference(t: Tissue, strokes, pull_up: int | None = None) -> dict:
    """Tear ``strokes``; before each step's update run the reference on the body's map as it is, after it
    compare the two. With ``pull_up`` (an axis), first grab the top of the tissue and pull it up and aside,
    and keep holding it with two physics steps after every sample, so the tissue is torn in motion: particles
    displaced and moving, vertices drawn away from rest. Returns counts of what the steps did."""
    counts = {"steps": 0, "new": 0, "retired": 0}
    pending = []
    tool = None

    def before_update(r):
        soft, mesh = t.soft, t.mesh
        old = int(r.record.vertex_ids.min()) if len(r.record.vertex_ids) else mesh.vertex_count
        before = map_state(soft, old)
        stroke_lips = {int(v): soft.lip_dir[v].copy() for v in np.flatnonzero(soft.lip_stroke == r.stroke)}
        expect = tear_update_reference(
            before, old, r.record.face_vert, r.record.face_bary, r.root_corners, r.removed_corners, r.plane,
            r.lip_slots, r.lip_dirs, r.plane_tol, {v: mesh.vertex_pos[v].copy() for v in range(mesh.vertex_count)},
            soft.cut_history(r), stroke_lips)
        counts["steps"] += 1
        counts["new"] += expect["next_id"] - before["next_id"]
        counts["retired"] += len(expect["retired"])
        pending.append((before, expect))

    def after_sample():
        while pending:
            assert_map_matches(t.soft, *pending.pop())
        if tool is not None:
            t.run(2, {"g": tool})

    if pull_up is not None:
        drawn = t.drawn()
        tool = t.mesh.vertex_pos[drawn[np.argmax(t.mesh.vertex_pos[drawn, pull_up])]].copy()
        assert t.soft.grab("g", tool, 0.01 * t.mesh.extent()) >= 0
        way = np.full(3, 0.4)
        way[pull_up] = 1.0
        for _ in range(10):
            tool = tool + 0.005 * t.mesh.extent() * way
            t.run(1, {"g": tool})
    for samples in strokes:
        t.stroke(samples, before_update=before_update, between=after_sample)
    return counts


# 4 mm: a gap wide enough that some particles lose every vertex to it, so that retiring them is checked too
@pytest.mark.parametrize("width,pull", [(0.0, False), (0.0, True), (0.004, True)])
def test_tear_update_matches_reference_on_slab(width, pull):
    t = Tissue(slab_mesh(), d=SLAB_D, width=width)
    counts = run_against_reference(t, random_slab_strokes(np.random.default_rng(5), 4), 2 if pull else None)
    assert counts["steps"] > 20 and counts["new"] > 0
    assert (counts["retired"] > 0) == (width > 0)
    if pull:
        assert t.soft.max_displacement() > 0.003


@pytest.mark.parametrize("width", [0.0, 0.01])
def test_tear_update_matches_reference_on_bunny(width):
    t = Tissue(shared_mesh("bunny_3365.obj"), d=0.1, width=width)
    counts = run_against_reference(t, random_mesh_strokes(t.mesh, np.random.default_rng(8), 3), pull_up=1)
    assert counts["steps"] > 15 and counts["new"] > 0
    assert t.soft.max_displacement() > 0.01


# -- 5. the opposite-sides rule through tears --------------------------------------------------------------------


def slit_ends(t: Tissue) -> set:
    """Vertices on the tear itself that are no lip: the closed ends of a slit (and its snapped end points),
    within the plane tolerance a step was planned with of its quad. They join the two sides, so they belong to both."""
    pos = t.mesh.vertex_pos[: t.mesh.vertex_count]
    lips = {int(v) for r, _ in t.steps for v in r.lip_slots}
    out = set()
    for r, quad in t.steps:
        n, d = r.plane[:3], r.plane[3]
        on = np.flatnonzero(np.abs(pos @ n - d) <= r.plane_tol)
        if not len(on):
            continue
        e1 = quad[1] - quad[0]
        e1 = e1 / np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        corners = np.stack([(quad - quad[0]) @ e1, (quad - quad[0]) @ e2], axis=1)
        xy = np.stack([(pos[on] - quad[0]) @ e1, (pos[on] - quad[0]) @ e2], axis=1)
        c = corners.mean(axis=0)  # grown by the tolerance, so a vertex snapped onto an edge counts
        scale = 1.0 + r.plane_tol / max(np.linalg.norm(corners - c, axis=1).min(), 1e-12)
        inside = in_hull_2d(xy, c + (corners - c) * scale)
        out |= {int(v) for v in on[inside]} - lips
    return out


def nearest_steps(t: Tissue) -> np.ndarray:
    """For every vertex slot, the step of the tear (over all strokes) whose blade passed nearest to it: the
    distance to the segment between the blade's midpoints before and after the step, across the blade."""
    pos = t.mesh.vertex_pos[: t.mesh.vertex_count]
    dist = np.empty((len(t.steps), len(pos)))
    for j, (_, quad) in enumerate(t.steps):
        m0, m1 = 0.5 * (quad[0] + quad[1]), 0.5 * (quad[2] + quad[3])
        b = (quad[1] - quad[0]) / np.linalg.norm(quad[1] - quad[0])
        u = (pos - m0) - np.outer((pos - m0) @ b, b)
        w = (m1 - m0) - ((m1 - m0) @ b) * b
        tt = np.clip(u @ w / (w @ w), 0.0, 1.0)
        dist[j] = np.linalg.norm(u - tt[:, None] * w, axis=1)
    return np.argmin(dist, axis=0)


def straddling(t: Tissue) -> list:
    """(step, particle, u, v) for every member pair of one particle across the tear: its segment strictly
    crosses the swept quad of a step (both ends off its plane by more than the plane tolerance) that is the
    step nearest to both of them, so they face each other across that part of the tear. A pair that only
    passes through the tear on a straight line while both lie on one side of a curving cut, and pairs with a
    slit end (see slit_ends), are not across it."""
    ends = slit_ends(t)
    near = nearest_steps(t)
    return [(j, *b) for j, (r, quad) in enumerate(t.steps) for b in members_across(t.soft, r.plane, quad, r.plane_tol)
            if b[1] not in ends and b[2] not in ends and near[b[1]] == near[b[2]] == j]


def tear_collecting_lips(t: Tissue, strokes) -> list:
    """Tear ``strokes``, checking the particle map after each; returns the lip copy pairs of every step."""
    lips = []
    high = t.soft.p_high

    def collect(r):
        lips.extend(lip_pairs(t.mesh, r))

    for samples in strokes:
        t.stroke(samples, before_update=collect)
        assert_particle_map_sound(t.soft)
        member_of = {v: set(ws) for v, ws in memberships(t.soft).items()}
        for a, b in lips:
            shared = member_of[a] & member_of[b]
            assert not shared, f"the two copies {a}, {b} of a lip vertex share particles {sorted(shared)}"
    assert len(t.steps) > 5 and t.soft.p_high > high  # it tore, and split particles
    assert (len(lips) > 0) == (t.engine.width == 0.0)
    return lips


SHARED_TEARS = [("bunny_3365.obj", 0.1, 0.0), ("bunny_3365.obj", 0.1, 0.01), ("spot.obj", None, 0.0),
                ("spot.obj", None, 0.02)]


@pytest.mark.parametrize("width", [0.0, 0.002])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_straight_cut_leaves_no_particle_across_it_on_slab(width, seed):
    t = Tissue(slab_mesh(), d=SLAB_D, width=width)
    tear_collecting_lips(t, [straight_slab_stroke(np.random.default_rng(seed))])
    assert not straddling(t)


@pytest.mark.parametrize("name,d,width", SHARED_TEARS)
def test_a_straight_cut_leaves_no_particle_across_it_on_shared_models(name, d, width):
    t = Tissue(shared_mesh(name), d=d, width=width)
    tear_collecting_lips(t, [straight_mesh_stroke(t.mesh, np.random.default_rng(6))])
    assert not straddling(t)


@pytest.mark.parametrize("width", [0.0, 0.002])
@pytest.mark.parametrize("seed", [1, 2])
def test_random_tears_keep_the_particle_map_sound_and_lip_copies_apart_on_slab(width, seed):
    t = Tissue(slab_mesh(), d=SLAB_D, width=width)
    tear_collecting_lips(t, random_slab_strokes(np.random.default_rng(seed), 5))


@pytest.mark.parametrize("name,d,width", SHARED_TEARS)
def test_random_tears_keep_the_particle_map_sound_and_lip_copies_apart_on_shared_models(name, d, width):
    t = Tissue(shared_mesh(name), d=d, width=width)
    tear_collecting_lips(t, random_mesh_strokes(t.mesh, np.random.default_rng(4), 3))


def facing_lips(t: Tissue, within: float) -> list:
    """Pairs of lip vertices of the tear's steps on opposite lips (fans facing away from each other) closer
    than ``within`` that share a particle: the two lips coupled."""
    pos = t.mesh.vertex_pos
    lips = {}
    for r, _ in t.steps:
        for v, d in zip(r.lip_slots, r.lip_dirs):
            lips[int(v)] = d
    member_of = {v: set(ws) for v, ws in memberships(t.soft).items()}
    vs = sorted(lips)
    return [(u, v) for i, u in enumerate(vs) for v in vs[i + 1:]
            if lips[u] @ lips[v] < 0 and np.linalg.norm(pos[u] - pos[v]) < within
            and member_of.get(u, set()) & member_of.get(v, set())]


@pytest.mark.parametrize("turn", [0.5, -0.5, 1.0])
def test_a_turning_cut_leaves_no_particle_across_it(turn):
    """The smallest case: two 1.5 mm steps through the slab, the second turned. The lips behind the turn
    are classified by the step they lie along, not by the turned step's plane (which they may be on the wrong
    side of), so no particle holds vertices of both lips anywhere near the turn."""
    t = Tissue(slab_mesh(), d=SLAB_D)
    for x, y in [(0.0, 0.0003), (0.0015, 0.0003),
                 (0.0015 + 0.0015 * math.cos(turn), 0.0003 + 0.0015 * math.sin(turn))]:
        tip = np.array([x, y, -0.019])
        t.cut(tip, tip + np.array([0.0, 0.0, 0.03]))
    assert len(t.steps) == 2
    assert not straddling(t)
    assert not facing_lips(t, within=0.002)


@pytest.mark.parametrize("width", [0.0, 0.002])
def test_random_tears_leave_no_particle_across_them_on_slab(width):
    t = Tissue(slab_mesh(), d=SLAB_D, width=width)
    tear_collecting_lips(t, random_slab_strokes(np.random.default_rng(1), 5))
    assert not straddling(t)
    assert not facing_lips(t, within=0.002)


@pytest.mark.parametrize("name,d,width", [c for c in SHARED_TEARS if c[2] == 0.0] + [("spot.obj", None, 0.02)])
def test_random_tears_leave_no_particle_across_them_on_shared_models(name, d, width):
    t = Tissue(shared_mesh(name), d=d, width=width)
    tear_collecting_lips(t, random_mesh_strokes(t.mesh, np.random.default_rng(4), 3))
    assert not straddling(t)
    assert not facing_lips(t, within=0.002 * t.mesh.extent() / 0.12)


# -- 6. pulling one lip ----------------------------------------------------------------------------------------


def test_pulling_one_lip_leaves_the_other_behind():
    t = Tissue(slab_mesh(), d=SLAB_D)
    lips = []
    for x in np.arange(-0.03, 0.03 + 1e-9, 0.0015):
        tip = np.array([x, 0.0003, -0.019])
        r = t.cut(tip, tip + np.array([0.0, 0.0, 0.03]))
        if not r.record.is_empty:
            lips += [(a, b, r.lip_dirs[list(r.lip_slots).index(a)]) for a, b in lip_pairs(t.mesh, r)]
    soft, pos = t.soft, t.mesh.vertex_pos
    # the lip pair on the top surface nearest the middle of the cut
    top = [(a, b, n) for a, b, n in lips if pos[a, 2] == 0.0]
    a, b, away = min(top, key=lambda l: abs(pos[l[0], 0]))
    rest_a, rest_b = pos[a].copy(), pos[b].copy()
    tool = pos[a] + 0.0005 * away  # on a's side of the cut
    assert soft.grab("g", tool, 0.002) == a
    start = tool.copy()
    for i in range(1, 46):  # 1 cm away from the cut, perpendicular to it, over 0.5 s at 90 Hz
        tool = start + 0.01 * (i / 45) * away
        t.run(1, {"g": tool})
    moved_a = np.linalg.norm(pos[a] - rest_a)
    moved_b = np.linalg.norm(pos[b] - rest_b)
    assert np.abs(pos[a] - (tool - 0.0005 * away)).max() <= 1e-9  # the held vertex is where the tool holds it
    assert moved_a == pytest.approx(0.01, abs=1e-9)
    assert moved_b < 0.05 * moved_a  # 0.3 % when written; the requirement is under 25 %


# -- 7. a grab drags a neighbourhood ---------------------------------------------------------------------------


def test_a_grab_drags_its_neighbourhood_with_a_falloff():
    t = Tissue(slab_mesh(), d=SLAB_D)
    soft, pos = t.soft, t.mesh.vertex_pos
    rest = pos.copy()
    centre = np.array([0.0, 0.0, 0.0])
    v = soft.grab("g", centre, 0.003)
    assert v >= 0
    held = set()
    for p in soft.vm_part[v, : soft.vm_n[v]]:
        held |= set(soft.members()[int(p)].tolist())
    tool = centre.copy()
    for i in range(1, 46):  # lift 1 cm over 0.5 s, then hold for 1 s
        tool = centre + np.array([0.0, 0.0, 0.01 * i / 45])
        t.run(1, {"g": tool})
    t.run(90, {"g": tool})
    drawn = t.drawn()
    disp = np.linalg.norm(pos[drawn] - rest[drawn], axis=1)
    dist = np.linalg.norm(rest[drawn] - rest[v], axis=1)
    outside = np.array([u not in held for u in drawn])
    assert outside.any() and disp[outside].max() > 0.0005, "nothing beyond the held particles moved"
    assert (disp[outside] > 0.0005).sum() >= 10
    edges = np.arange(0.0, 0.07, 0.01)
    means = [disp[(dist >= lo) & (dist < hi)].mean() for lo, hi in zip(edges[:-1], edges[1:])]
    assert all(a > b for a, b in zip(means, means[1:])), f"mean displacement by distance: {means}"
    assert means[0] > 0.005 and means[-1] < 0.1 * means[0]


# -- 8. release, stability, determinism ------------------------------------------------------------------------


def pull_and_release(dt, steps_after, d=SLAB_D, tear=True):
    """Tear the slab, pull a point near the cut 1 cm up and sideways over 0.5 s, release, and keep stepping.
    Returns the tissue, the energy at release, the particle speeds after release and the largest particle
    displacement seen."""
    t = Tissue(slab_mesh(), d=d)
    if tear:
        straight_slab_cut(t, -0.02, 0.02)
    grip = np.array([0.005, 0.004, 0.0])
    assert t.soft.grab("g", grip, 0.003) >= 0
    n = max(1, round(0.5 / dt))
    peak = 0.0
    for i in range(1, n + 1):
        t.run(1, {"g": grip + np.array([0.0, 0.005, 0.0087]) * i / n}, dt=dt)
        peak = max(peak, t.soft.max_displacement())
    t.soft.release("g")
    energy0 = t.soft.energy()
    speeds = []
    for _ in range(steps_after):
        speeds.append(t.run(1, dt=dt))
        peak = max(peak, t.soft.max_displacement())
    return t, energy0, speeds, peak


def settle_within(t: Tissue, steps: int, dt=DT) -> bool:
    tol = 1e-4 * t.mesh.extent()
    for _ in range(steps):
        if t.soft.settle(tol):
            return True
        t.run(1, dt=dt)
    return False


def test_motion_dies_out_after_release_and_settles_exactly_at_rest():
    t, e0, _, _ = pull_and_release(DT, 180)
    assert e0 > 1e-3
    assert t.soft.energy() < 1e-6 * e0  # 2 s after release (the requirement is under 1 %)
    assert settle_within(t, 900), "the soft body never settled"
    drawn = t.drawn()
    assert np.array_equal(t.mesh.vertex_pos[drawn], t.soft.rest_v[drawn])
    assert t.soft.energy() == 0.0


def test_settle_refuses_while_held_or_moving():
    t = Tissue(slab_mesh(), d=SLAB_D)
    grip = np.array([0.0, 0.0, 0.0])
    t.soft.grab("g", grip, 0.003)
    t.run(10, {"g": grip + np.array([0.0, 0.0, 0.005])})
    assert not t.soft.settle(1.0)  # held
    t.soft.release("g")
    moved = t.mesh.vertex_pos.copy()
    assert not t.soft.settle(1e-4 * t.mesh.extent())  # moving
    assert np.array_equal(t.mesh.vertex_pos, moved) and t.soft.max_displacement() > 0.001


@pytest.mark.parametrize("rate", [72, 90, 120])
def test_stable_and_comes_to_rest_at_each_rate(rate):
    t, e0, speeds, peak = pull_and_release(1.0 / rate, 3 * rate)
    drawn = t.drawn()
    assert np.isfinite(t.mesh.vertex_pos[drawn]).all() and np.isfinite(speeds).all()
    assert np.isfinite(t.soft.p_pos[t.soft.alive_particles()]).all()
    assert 0.005 < peak < 0.015  # never flung beyond the 1 cm pull
    assert t.soft.energy() < 1e-6 * e0  # 3 s after release
    assert speeds[-1] < 1e-6 * max(speeds)
    assert settle_within(t, 2 * rate, 1.0 / rate), "the soft body never came to rest"


def test_identical_runs_are_bitwise_identical():
    a, _, sa, _ = pull_and_release(DT, 30)
    b, _, sb, _ = pull_and_release(DT, 30)
    assert sa == sb
    assert np.array_equal(a.mesh.vertex_pos, b.mesh.vertex_pos)
    assert np.array_equal(a.soft.p_pos, b.soft.p_pos) and np.array_equal(a.soft.p_vel, b.soft.p_vel)


# -- 9. probe and collider -------------------------------------------------------------------------------------


def test_a_sphere_pushes_the_surface_out_and_the_tissue_springs_back():
    t = Tissue(slab_mesh(), d=SLAB_D)
    soft, pos = t.soft, t.mesh.vertex_pos
    drawn = t.drawn()
    rest = pos.copy()
    r = 0.006
    centre = np.array([0.0005, -0.0003, r - 0.003])  # 3 mm into the top surface
    sphere = np.append(centre, r)[None, :]
    inside0 = drawn[np.linalg.norm(rest[drawn] - centre, axis=1) < r]
    under = inside0[np.argmin(np.linalg.norm(rest[inside0, :2] - centre[:2], axis=1))]
    assert len(inside0) >= 5
    t.run(60, spheres=sphere)
    dist = np.linalg.norm(pos[drawn] - centre, axis=1)
    assert dist.min() >= r - 2e-5, f"a vertex is {1000 * (r - dist.min()):.3f} mm inside the sphere"
    # the surface under it was pushed down and now rests against it: out to its surface, not beyond
    assert abs(np.linalg.norm(pos[inside0] - centre, axis=1).min() - r) <= 2e-5
    assert (pos[inside0, 2] < rest[inside0, 2] - 0.0005).all()
    assert rest[under, 2] - pos[under, 2] > 0.002
    assert soft.p_vel[soft.alive_particles()].max() < 1e-5  # it came to rest against the sphere
    # removed: it springs back
    assert settle_within(t, 600), "the tissue never sprang back"
    assert np.array_equal(pos[drawn], rest[drawn])


# -- 10. parameters --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name,bad", [
    ("stiffness", -1.0), ("stiffness", 2e6), ("stiffness", math.nan), ("stiffness", math.inf),
    ("damping", -0.1), ("damping", 1e5), ("damping", math.nan),
    ("coupling", -0.01), ("coupling", 1.01), ("coupling", math.nan),
    ("rate", 5.0), ("rate", 2000.0), ("rate", math.inf), ("rate", "90"),
    ("d", 0.0), ("d", -0.01), ("d", math.nan), ("d", math.inf),
])
def test_params_refuse_out_of_range_values_naming_them(name, bad):
    with pytest.raises(ValueError, match=rf"^{name} "):
        PhysicsParams(**{name: bad}).checked()
    with pytest.raises(ValueError, match=rf"^{name} "):
        SoftBody(slab_mesh(), PhysicsParams(**{name: bad}))


def test_params_accept_their_range():
    for name, ok in (("stiffness", 0.0), ("stiffness", 1e6), ("damping", 0.0), ("damping", 1e4),
                     ("coupling", 0.0), ("coupling", 1.0), ("rate", 10.0), ("rate", 1000.0), ("d", 1e-6)):
        p = PhysicsParams(**{name: ok})
        assert p.checked() is p
    soft = SoftBody(slab_mesh(), PhysicsParams(d=SLAB_D))
    with pytest.raises(ValueError, match="^coupling "):
        soft.set_params(coupling=2.0)
    assert soft.params.coupling == PhysicsParams().coupling  # nothing changed


@pytest.mark.parametrize("name,bad", [("iterations", 0), ("iterations", -1), ("iterations", 2.5), ("d", "0.01"),
                                      ("d", True)])
def test_params_refuse_bad_iterations_and_a_d_that_is_no_number(name, bad):
    with pytest.raises(ValueError, match=rf"^{name} "):
        PhysicsParams(**{name: bad}).checked()


def test_set_params_refuses_a_new_range():
    soft = SoftBody(slab_mesh(), PhysicsParams(d=SLAB_D))
    with pytest.raises(ValueError, match="^d is fixed"):
        soft.set_params(d=0.02)
    assert soft.params.d == SLAB_D and soft.set_params(d=SLAB_D, stiffness=900.0).stiffness == 900.0


def test_a_step_planned_with_finer_snaps_splits_particles_by_its_own_plane_tolerance():
    """Random strokes over a sphere (seed 604, width 0; the tear tests' strokes): a step is planned again with
    other snaps, and vertices beside it lie within the engine's plane tolerance of the step's plane but beyond
    the tolerance that plan used, so the tear left them on one side. The particle map follows the plan's
    tolerance, as its reference twin does given it; with the engine's tolerance, as before, 4 vertices would
    sit in other particles. (Seed 234 showed this until width-0 tears shaved caps at old lips: its step no
    longer needs a second plan.)"""
    import copy
    import dataclasses

    from test_tear import random_blades

    from meshcheck import icosphere

    pos, faces = icosphere(3, 0.05)
    mesh = TissueMesh(pos, faces)
    engine = TearEngine(mesh)
    soft = SoftBody(mesh)
    finer = differ = 0
    for stroke in random_blades(pos, np.random.default_rng(604)):
        for tip, end in stroke:
            r = engine.step(BladeSample(tip, end, True))
            if r.record.is_empty:
                continue
            if r.plane_tol == engine.tol.plane:
                soft.after_tear(r)
                continue
            finer += 1
            assert r.plane_tol in {t.plane for t in engine._replan_tols}
            old = int(r.record.vertex_ids.min()) if len(r.record.vertex_ids) else mesh.vertex_count
            before = map_state(soft, old)
            pos_v = {v: mesh.vertex_pos[v].copy() for v in range(mesh.vertex_count)}
            stroke_lips = {int(v): soft.lip_dir[v].copy() for v in np.flatnonzero(soft.lip_stroke == r.stroke)}
            expect = tear_update_reference(
                before, old, r.record.face_vert, r.record.face_bary, r.root_corners, r.removed_corners, r.plane,
                r.lip_slots, r.lip_dirs, r.plane_tol, pos_v, soft.cut_history(r), stroke_lips)
            coarse = copy.deepcopy(soft)
            coarse.after_tear(dataclasses.replace(r, plane_tol=engine.tol.plane))
            soft.after_tear(r)
            assert_map_matches(soft, before, expect)
            differ += int((coarse.vm_n[: mesh.vertex_count] != soft.vm_n[: mesh.vertex_count]).sum())
        engine.end_stroke()
    assert finer >= 1 and differ >= 1
