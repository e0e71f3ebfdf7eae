"""Slow, obvious twins of the soft-body kernels, for the tests to check the fast ones against.

They follow the rules in words, with Python loops, sets and whole-array numpy, and no cleverness: no grid,
no hash table, no in-place bookkeeping shared between phases.
"""

from __future__ import annotations

import numpy as np

from .particles import membership_weight


def decompose_reference(pos: np.ndarray, use: np.ndarray, d: float):
    """Greedy range-d clustering by brute force: (seeds, members per particle, centroids)."""
    covered = np.zeros(len(pos), bool)
    seeds, members, centroids = [], [], []
    for s in range(len(pos)):
        if not use[s] or covered[s]:
            continue
        dist = np.linalg.norm(pos - pos[s], axis=1)
        m = np.flatnonzero(use & (dist <= d))
        covered[m] = True
        seeds.append(s)
        members.append(m)
        centroids.append(pos[m].mean(axis=0))
    return np.array(seeds), members, np.array(centroids)


def weights_reference(pos, members, centroids, d):
    """{vertex: {particle: normalised weight}} from the decomposition's rule."""
    raw: dict[int, dict[int, float]] = {}
    for p, m in enumerate(members):
        for v in m:
            raw.setdefault(int(v), {})[p] = float(membership_weight(np.linalg.norm(pos[v] - centroids[p]), d))
    return {v: {p: w / sum(ws.values()) for p, w in ws.items()} for v, ws in raw.items()}


def coupling_pairs_reference(memberships: dict[int, list[int]]) -> set[tuple[int, int]]:
    """Every pair of particles that share a vertex."""
    pairs = set()
    for parts in memberships.values():
        for a in parts:
            for b in parts:
                if a < b:
                    pairs.add((a, b))
    return pairs


def physics_step_reference(dt, stiffness, damping, coupling, iterations, p_rest, p_pos, p_vel, p_alive, p_kin,
                           p_target, pairs, pair_len, spheres, rest_v, weights: dict[int, dict[int, float]],
                           drawn_pos):
    """The physics step of :func:`lacero_server.softbody.kernels.physics_step`, written out plainly.

    ``weights``: {vertex: {particle: weight}} of the drawn vertices; ``drawn_pos`` the positions they were
    drawn at before this step (for finding the vertices near a sphere). Returns new (p_pos, p_vel, vertex
    positions {vertex: xyz})."""
    x = p_pos.copy()
    v = p_vel.copy()
    alive = np.flatnonzero(p_alive)
    pred = x.copy()
    for p in alive:
        if p_kin[p]:
            pred[p] = p_target[p]
        else:
            v_new = (v[p] - dt * stiffness * (x[p] - p_rest[p])) / (1 + dt * damping + dt * dt * stiffness)
            pred[p] = x[p] + dt * v_new
    k_round = 1.0 - (1.0 - coupling) ** (1.0 / iterations) if coupling < 1.0 else 1.0

    def vertex_at(vert, xs):
        return rest_v[vert] + sum(w * (xs[p] - p_rest[p]) for p, w in weights[vert].items())

    near = [vert for vert in weights
            if any(np.linalg.norm(drawn_pos[vert] - s[:3]) <= 2 * s[3] for s in spheres)]
    for _ in range(iterations):
        for (a, b), length in zip(pairs, pair_len):
            wa, wb = (0.0 if p_kin[a] else 1.0), (0.0 if p_kin[b] else 1.0)
            if wa + wb == 0:
                continue
            delta = pred[a] - pred[b]
            dist = np.linalg.norm(delta)
            if dist <= 1e-300:
                continue
            corr = k_round * (dist - length) / (dist * (wa + wb)) * delta
            pred[a] = pred[a] - wa * corr
            pred[b] = pred[b] + wb * corr
        if not near:
            continue
        push = {}
        for vert in near:
            xv = vertex_at(vert, pred)
            for s in spheres:
                off = xv - s[:3]
                dist = np.linalg.norm(off)
                if dist >= s[3] or dist <= 1e-300:
                    continue
                for p, w in weights[vert].items():
                    acc, wsum = push.get(p, (np.zeros(3), 0.0))
                    push[p] = (acc + w * (s[3] - dist) / dist * off, wsum + w)
        for p, (acc, wsum) in push.items():
            if wsum > 0 and not p_kin[p]:
                pred[p] = pred[p] + acc / wsum
    for p in alive:
        v[p] = (pred[p] - x[p]) / dt
        x[p] = pred[p]
    return x, v, {vert: vertex_at(vert, x) for vert in weights}


def nearest_step_reference(x, history) -> int:
    """The row of ``history`` (plane n, d, blade midpoints before and after, blade direction) whose blade path
    passes nearest to x, measured across the blade; ties go to the later row."""
    best, best_d = len(history) - 1, np.inf
    for j, row in enumerate(history):
        m0, m1, b = row[4:7], row[7:10], row[10:13]
        u = (x - m0) - np.dot(x - m0, b) * b
        w = (m1 - m0) - np.dot(m1 - m0, b) * b
        t = float(np.clip(np.dot(u, w) / np.dot(w, w), 0.0, 1.0)) if np.dot(w, w) > 0 else 0.0
        dist = float(np.linalg.norm(u - t * w))
        if dist <= best_d:
            best, best_d = j, dist
    return best


def tear_update_reference(state: dict, old_count: int, face_vert, face_bary, root_corners, removed_corners,
                          plane, lip_slots, lip_dirs, eps: float, pos_v, history=None,
                          stroke_lips: dict | None = None) -> dict:
    """The particle map after one applied tear step, following the rules of SoftBody.after_tear plainly.

    ``state`` (not changed) is the map before the step, as plain containers:

    - ``rest_v`` {vertex: rest xyz}, ``ref`` {vertex: live face corners referencing it};
    - ``raw`` and ``w`` {vertex: {particle: blend weight}}: as fixed at decomposition, and normalised;
    - ``disp`` and ``vel`` {particle: xyz}: displacement from its rest centroid, and velocity, of every live
      particle; ``next_id``: the id the next new particle takes.

    The step is given as the tear engine reports it (record face corners and barycentric coordinates, the
    corners of each written face's root and of each removed face, the swept plane (n, d), the lips and their
    directions) and ``pos_v`` {vertex: xyz} (the positions the tear was made at). ``history`` is the stroke's
    recent steps as SoftBody.cut_history gives them (this one last, each with its plane tolerance; None: this
    step alone, with ``eps``) and
    ``stroke_lips`` {vertex: fan direction} the lips of the stroke's earlier steps. Returns the state after the
    step, with ``p_rest`` {particle: rest centroid} of every live particle and ``retired`` (the particles
    that lost their last vertex) added.
    """
    rest_v = {v: np.array(x, np.float64) for v, x in state["rest_v"].items()}
    ref = dict(state["ref"])
    raw = {v: dict(ws) for v, ws in state["raw"].items()}
    w = {v: dict(ws) for v, ws in state["w"].items()}
    disp = {p: np.array(x, np.float64) for p, x in state["disp"].items()}
    vel = {p: np.array(x, np.float64) for p, x in state["vel"].items()}
    next_id = int(state["next_id"])
    n_vec = np.asarray(plane[:3], np.float64)
    offset = float(plane[3])
    face_vert = np.asarray(face_vert)

    def particles_of(vs):
        return {p for v in vs for p in raw.get(int(v), {})}

    def _renamed(weights: dict, old, new) -> dict:
        """``weights`` with the key ``old`` renamed ``new``, in the same place of the order."""
        return {(new if k == old else k): x for k, x in weights.items()}

    # live references: the removed faces no longer count, the written ones do
    for u in np.asarray(removed_corners).ravel():
        ref[int(u)] = ref.get(int(u), 0) - 1
    for u in face_vert.ravel():
        ref[int(u)] = ref.get(int(u), 0) + 1

    # a new vertex joins the particles of the root corners it was made from (of the first written face that
    # uses it), each with the corner's barycentric coordinate times the corner's weight; its rest position is
    # the same combination of the corners' rest positions
    new_vertices = []
    for i, corners in enumerate(face_vert):
        for c, v in enumerate(corners):
            v = int(v)
            if v < old_count or v in new_vertices:
                continue
            new_vertices.append(v)
            rest = np.zeros(3)
            cand: dict[int, float] = {}
            for j in range(3):
                b = float(face_bary[i, c, j])
                u = int(root_corners[i, j])
                rest = rest + b * rest_v[u]
                if b <= 1e-12:
                    continue
                for p, wu in w[u].items():
                    cand[p] = cand.get(p, 0.0) + b * wu
            rest_v[v] = rest
            raw[v] = dict(sorted(cand.items(), key=lambda item: -item[1]))  # strongest first
            w[v] = {p: x / sum(raw[v].values()) for p, x in raw[v].items()}

    # the particles around the torn faces: those of the new vertices and of the corners of the removed and
    # root faces (as they were before anything left them)
    around = set(new_vertices) | {int(u) for u in np.asarray(removed_corners).ravel()} \
        | {int(u) for u in np.asarray(root_corners).ravel()}
    affected = particles_of(around)
    changed: set[int] = set(new_vertices)

    # a vertex no live face references leaves its particles
    for u in {int(u) for u in np.asarray(removed_corners).ravel()}:
        if ref[u] == 0 and raw.get(u):
            raw[u], w[u] = {}, {}
            changed.add(u)

    # the side of the cut every vertex is on: the cut near it is the stroke's step whose blade passed nearest;
    # a lip vertex of the stroke (this step's lips, or the earlier steps') by its fan's direction, others by
    # that step's plane
    if history is None:
        history = np.concatenate([n_vec, [offset], np.zeros(9), [eps]])[None]
    lips = dict(stroke_lips or {})
    for v, direction in zip(np.asarray(lip_slots), np.asarray(lip_dirs)):
        lips[int(v)] = np.asarray(direction, np.float64)

    def side(v):
        row = history[nearest_step_reference(np.asarray(pos_v[v], np.float64), history)]
        if v in lips:
            return 1 if float(np.dot(lips[v], row[:3])) >= 0 else -1
        s = float(np.dot(row[:3], pos_v[v])) - float(row[3])
        return 1 if s > row[13] else (-1 if s < -row[13] else 0)

    members = {p: set() for p in affected}
    for v, ws in raw.items():
        for p in ws:
            if p in members:
                members[p].add(v)

    # a particle with members on both sides keeps its larger side (the plus side on a tie); a real minority
    # (a quarter or more of the members off the plane) becomes a new particle, which the members on the plane
    # join as well; a smaller minority (a fringe) just leaves
    moves: dict[int, int] = {}  # particle -> the new particle its minority moves to (real splits)
    fringe: dict[int, int] = {}  # particle -> the side its fringe is on
    for p in sorted(affected):
        plus = [v for v in members[p] if side(v) > 0]
        minus = [v for v in members[p] if side(v) < 0]
        if not plus or not minus:
            continue
        minority = -1 if len(minus) <= len(plus) else 1
        if 4 * min(len(plus), len(minus)) >= len(plus) + len(minus):
            q = next_id
            next_id += 1
            disp[q], vel[q] = disp[p].copy(), vel[p].copy()
            moves[p] = q
            for v in members[p]:
                s = side(v)
                if s == minority:
                    raw[v] = _renamed(raw[v], p, q)
                    changed.add(v)
                elif s == 0:
                    raw[v][q] = raw[v][p]
                    changed.add(v)
        else:
            fringe[p] = minority
    # fringe members leave; a vertex that would be left with no particle keeps its strongest as a new particle
    # of its own side (one new particle per particle it came from)
    lone: dict[int, int] = {}
    for v in sorted(raw):
        leaving = [p for p in raw[v] if p in fringe and side(v) == fringe[p]]
        if not leaving:
            continue
        changed.add(v)
        if len(leaving) == len(raw[v]):
            best = max(leaving, key=lambda p: raw[v][p])  # the first of equals
            if best not in lone:
                q = next_id
                next_id += 1
                disp[q], vel[q] = disp[best].copy(), vel[best].copy()
                lone[best] = q
            raw[v] = _renamed(raw[v], best, lone[best])
            leaving.remove(best)
        for p in leaving:
            del raw[v][p]
    for v in changed:
        total = sum(raw[v].values())
        w[v] = {p: (x / total if total > 0 else 1.0 / len(raw[v])) for p, x in raw[v].items()}

    # every particle now re-centres on its members' rest positions; one with no member retires
    members = {}
    for v, ws in raw.items():
        for p in ws:
            members.setdefault(p, []).append(v)
    retired = set(disp) - set(members)
    p_rest = {p: np.mean([rest_v[v] for v in vs], axis=0) for p, vs in members.items()}
    disp = {p: x for p, x in disp.items() if p in members}
    vel = {p: x for p, x in vel.items() if p in members}
    return dict(rest_v=rest_v, ref=ref, raw=raw, w=w, disp=disp, vel=vel, next_id=next_id, p_rest=p_rest,
                retired=retired)
