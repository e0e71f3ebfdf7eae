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
