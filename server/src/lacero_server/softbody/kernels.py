"""Numba kernels of the soft body: coupling pairs, the particle-map update after a tear step, one physics step.

Each has a slow, obvious twin in :mod:`lacero_server.softbody.reference`, and the tests check that they agree.
Kernels take arrays and scalars only, never raise, and report a full buffer with a negative return value.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# ----------------------------------------------------------------------------------------------------------
# Coupling: one distance constraint per pair of particles that share a vertex.


@njit(cache=True, nogil=True)
def update_pairs(pairs, pair_len, npairs, only, vm_part, vm_n, verts, p_rest):
    """Coupling: one distance constraint per pair (a < b) of particles that share a vertex.

    Drops the first ``npairs`` pairs that involve a particle flagged in ``only`` and appends every pair with a
    flagged particle that shares one of the vertex slots ``verts`` (all members of the flagged particles),
    with its rest length |rest_a - rest_b|. Returns the new pair count, or -1 when ``pairs`` is too small
    (the kept pairs are then compacted but the new ones incomplete: rebuild from scratch with more room)."""
    j = 0
    for c in range(npairs):
        a = pairs[c, 0]
        b = pairs[c, 1]
        if only[a] or only[b]:
            continue
        pairs[j, 0] = a
        pairs[j, 1] = b
        pair_len[j] = pair_len[c]
        j += 1
    cap = pairs.shape[0]
    size = 64
    while size < 4 * (cap - j) and size < (1 << 24):
        size *= 2
    table = np.full(size, -1, np.int64)
    mask = size - 1
    for t in range(verts.shape[0]):
        v = verts[t]
        k = vm_n[v]
        for i in range(k):
            for m in range(i + 1, k):
                a = np.int64(vm_part[v, i])
                b = np.int64(vm_part[v, m])
                if a == b:
                    continue
                if a > b:
                    a, b = b, a
                if not (only[a] or only[b]):
                    continue
                key = (a << 32) | b
                h = (a * 1000003 + b * 7919) & mask
                while table[h] != -1 and table[h] != key:
                    h = (h + 1) & mask
                if table[h] == key:
                    continue
                if j >= cap:
                    return -1
                table[h] = key
                pairs[j, 0] = a
                pairs[j, 1] = b
                dx = p_rest[a, 0] - p_rest[b, 0]
                dy = p_rest[a, 1] - p_rest[b, 1]
                dz = p_rest[a, 2] - p_rest[b, 2]
                pair_len[j] = np.sqrt(dx * dx + dy * dy + dz * dz)
                j += 1
    return j


# ----------------------------------------------------------------------------------------------------------
# The particle map after a tear step.


#: columns of a cut-history row: plane n (3), d, blade midpoint before (3) and after (3), blade direction (3),
#: and the plane tolerance the step was planned with (a vertex nearer its plane lies on it)
HISTORY_COLUMNS = 14


@njit(cache=True, nogil=True)
def push_history(buf, count, plane, quad, eps):
    """Append a step (its plane n, d, swept quad tip0, end0, end1, tip1 and plane tolerance ``eps``) to a
    stroke's history ``buf`` (rows of HISTORY_COLUMNS, the oldest dropped when full). Returns the number of rows
    in use."""
    h = buf.shape[0]
    if count == h:
        for j in range(h - 1):
            for c in range(HISTORY_COLUMNS):
                buf[j, c] = buf[j + 1, c]
        count = h - 1
    row = buf[count]
    bl = 0.0
    for a in range(3):
        row[a] = plane[a]
        row[4 + a] = 0.5 * (quad[0, a] + quad[1, a])
        row[7 + a] = 0.5 * (quad[3, a] + quad[2, a])
        row[10 + a] = quad[1, a] - quad[0, a]
        bl += row[10 + a] * row[10 + a]
    row[3] = plane[3]
    row[13] = eps
    bl = np.sqrt(bl)
    for a in range(3):
        row[10 + a] = row[10 + a] / bl if bl > 0 else 0.0
    return count + 1


@njit(cache=True, nogil=True)
def nearest_step(x0, x1, x2, hist):
    """The row of ``hist`` (the stroke's recent steps, the current one last) whose blade path passes nearest
    to the point: distance to the segment between the blade's midpoints, measured across the blade."""
    best = hist.shape[0] - 1
    best_d2 = 1e300
    for j in range(hist.shape[0]):
        bx, by, bz = hist[j, 10], hist[j, 11], hist[j, 12]
        ux, uy, uz = x0 - hist[j, 4], x1 - hist[j, 5], x2 - hist[j, 6]
        wx, wy, wz = hist[j, 7] - hist[j, 4], hist[j, 8] - hist[j, 5], hist[j, 9] - hist[j, 6]
        ub = ux * bx + uy * by + uz * bz
        wb = wx * bx + wy * by + wz * bz
        ux, uy, uz = ux - ub * bx, uy - ub * by, uz - ub * bz
        wx, wy, wz = wx - wb * bx, wy - wb * by, wz - wb * bz
        ww = wx * wx + wy * wy + wz * wz
        t = (ux * wx + uy * wy + uz * wz) / ww if ww > 0 else 0.0
        t = min(1.0, max(0.0, t))
        dx, dy, dz = ux - t * wx, uy - t * wy, uz - t * wz
        d2 = dx * dx + dy * dy + dz * dz
        if d2 <= best_d2:  # ties go to the later step
            best_d2 = d2
            best = j
    return best


@njit(cache=True, nogil=True)
def _side(v, pos_v, hist, lip_dir, lip_stroke, stroke):
    """The side of this stroke's cut vertex v is on: +1, -1, or 0 on the cut plane itself. The cut near v is
    the stroke's step whose blade passed nearest; a lip vertex of this stroke is on the side its fan faces,
    any other by the sign of its distance to that step's plane, beyond that step's plane tolerance."""
    # every recent step's plane usually agrees on the side, and then no step needs to be picked
    lip = lip_stroke[v] == stroke
    side = 0
    for j in range(hist.shape[0]):
        if lip:
            s = lip_dir[v, 0] * hist[j, 0] + lip_dir[v, 1] * hist[j, 1] + lip_dir[v, 2] * hist[j, 2]
            sj = 1 if s >= 0 else -1
        else:
            s = hist[j, 0] * pos_v[v, 0] + hist[j, 1] * pos_v[v, 1] + hist[j, 2] * pos_v[v, 2] - hist[j, 3]
            sj = 1 if s > hist[j, 13] else (-1 if s < -hist[j, 13] else 0)
        if j == 0:
            side = sj
        elif sj != side:
            side = 2
            break
    if side != 2:
        return side
    j = nearest_step(pos_v[v, 0], pos_v[v, 1], pos_v[v, 2], hist)
    if lip:
        s = lip_dir[v, 0] * hist[j, 0] + lip_dir[v, 1] * hist[j, 1] + lip_dir[v, 2] * hist[j, 2]
        return 1 if s >= 0 else -1
    s = hist[j, 0] * pos_v[v, 0] + hist[j, 1] * pos_v[v, 1] + hist[j, 2] * pos_v[v, 2] - hist[j, 3]
    if s > hist[j, 13]:
        return 1
    if s < -hist[j, 13]:
        return -1
    return 0


@njit(cache=True, nogil=True)
def _set_weights(vm_raw, vm_w, vm_n, v):
    total = 0.0
    for k in range(vm_n[v]):
        total += vm_raw[v, k]
    for k in range(vm_n[v]):
        vm_w[v, k] = vm_raw[v, k] / total if total > 0 else 1.0 / vm_n[v]


@njit(cache=True, nogil=True)
def member_lists(vm_part, vm_n, nvert, plist, plen):
    """Every particle's member list from the vertex-major table. Returns the longest, or -1 if a row of
    ``plist`` is too short (lists then incomplete)."""
    plen[:] = 0
    longest = 0
    for v in range(nvert):
        for k in range(vm_n[v]):
            p = vm_part[v, k]
            if plen[p] >= plist.shape[1]:
                return -1
            plist[p, plen[p]] = v
            plen[p] += 1
            if plen[p] > longest:
                longest = plen[p]
    return longest


@njit(cache=True, nogil=True)
def _new_particle(p, q, p_alive, p_vel, p_mark, affected, disp):
    """Slot q becomes a new particle split from p: same velocity, displacement and grid mark."""
    p_alive[q] = True
    affected[q] = True
    for a in range(3):
        p_vel[q, a] = p_vel[p, a]
        p_mark[q, a] = p_mark[p, a]
        disp[q, a] = disp[p, a]
    return q


@njit(cache=True, nogil=True)
def tear_update(old_count, nvert, new_ids, face_vert, face_bary, root_corners, removed_corners, hist, stroke,
                lip_slots, lip_dirs, rest_v, pos_v, ref, vm_part, vm_n, vm_raw, vm_w, p_rest, p_pos, p_vel,
                p_mark, p_count, p_alive, p_high, affected, lip_dir, lip_stroke, touched, plist, plen, vstamp, info):
    """Update the particle map for one applied tear step (see SoftBody.after_tear for the rules).

    ``affected`` (bool per particle slot) is all False on entry; on return it flags every particle whose
    membership changed, including the new ones (the caller rebuilds their coupling, then clears it).
    ``hist`` holds the stroke's recent steps (rows of HISTORY_COLUMNS, this step last); ``lip_dir`` and
    ``lip_stroke`` (per vertex slot) remember every lip vertex's fan direction and stroke, and this step's lips
    are written into them. ``touched`` (one int64 per vertex slot) receives the vertices that belong to an
    affected particle; ``info`` gets their count and the most particles any of them now has (``info[0]``,
    ``info[1]``), uses ``info[2]`` as the running stamp of ``vstamp`` (one int64 per vertex slot), and gets
    the longest member list (``info[3]``). ``plist``/``plen`` are every particle's member list (rows of
    ``plist``, one per particle slot): the update walks only the lists of affected particles, so its cost
    follows the torn region, and rewrites them. The caller keeps ``plist`` wider than the longest list plus
    the record's new vertices. Returns the new particle high-water mark, or -1 if the particle arrays have
    too few slots (nothing changed then)."""
    ncol = vm_part.shape[1]
    # capacity first, so a failure changes nothing: a split takes at most one new slot per particle
    if 2 * p_high > p_rest.shape[0]:
        return -1
    # 1. live references of every vertex slot
    for i in range(removed_corners.shape[0]):
        for c in range(3):
            ref[removed_corners[i, c]] -= 1
    for i in range(face_vert.shape[0]):
        for c in range(3):
            ref[face_vert[i, c]] += 1
    # 2. new vertices join the particles of the vertices they were made from, with interpolated weights
    done = np.zeros(new_ids.shape[0], np.bool_)
    cand_p = np.empty(3 * ncol, np.int64)
    cand_w = np.empty(3 * ncol)
    for i in range(face_vert.shape[0]):
        for c in range(3):
            v = face_vert[i, c]
            if v < old_count or done[v - old_count]:
                continue
            done[v - old_count] = True
            nc = 0
            for j in range(3):
                b = face_bary[i, c, j]
                u = root_corners[i, j]
                if b <= 1e-12:
                    continue
                for k in range(vm_n[u]):
                    p = vm_part[u, k]
                    found = -1
                    for q in range(nc):
                        if cand_p[q] == p:
                            found = q
                            break
                    if found < 0:
                        cand_p[nc] = p
                        cand_w[nc] = 0.0
                        found = nc
                        nc += 1
                    cand_w[found] += b * vm_w[u, k]
            # keep the ncol largest (in practice all of them)
            m = 0
            while m < ncol and nc > 0:
                best = 0
                for q in range(1, nc):
                    if cand_w[q] > cand_w[best]:
                        best = q
                vm_part[v, m] = cand_p[best]
                vm_raw[v, m] = cand_w[best]
                affected[cand_p[best]] = True
                p_count[cand_p[best]] += 1
                plist[cand_p[best], plen[cand_p[best]]] = v  # rewritten below with the other lists
                plen[cand_p[best]] += 1
                m += 1
                nc -= 1
                cand_p[best] = cand_p[nc]
                cand_w[best] = cand_w[nc]
            vm_n[v] = m
            _set_weights(vm_raw, vm_w, vm_n, v)
            # its rest position: where it is now less its particles' blended displacement (the same as the
            # barycentric blend of its parents' rest positions, and exactly its position when at rest)
            for a in range(3):
                acc = 0.0
                for k in range(m):
                    p = vm_part[v, k]
                    acc += vm_w[v, k] * (p_pos[p, a] - p_rest[p, a])
                rest_v[v, a] = pos_v[v, a] - acc
    # 3. the particles around the torn faces; vertices no live face references any more leave their particles
    for i in range(removed_corners.shape[0]):
        for c in range(3):
            u = removed_corners[i, c]
            for k in range(vm_n[u]):
                affected[vm_part[u, k]] = True
            if ref[u] == 0 and vm_n[u] > 0:
                for k in range(vm_n[u]):
                    p_count[vm_part[u, k]] -= 1
                vm_n[u] = 0
    for i in range(root_corners.shape[0]):
        for c in range(3):
            u = root_corners[i, c]
            for k in range(vm_n[u]):
                affected[vm_part[u, k]] = True
    # 4. which side of the cut each member of an affected particle is on; particles with members on both
    for i in range(lip_slots.shape[0]):
        v = lip_slots[i]
        lip_stroke[v] = stroke
        for a in range(3):
            lip_dir[v, a] = lip_dirs[i, a]
    nparticles = p_high
    nplus = np.zeros(nparticles, np.int64)
    nminus = np.zeros(nparticles, np.int64)
    # the members of affected particles (from their lists), each once, with their sides
    stamp = info[2] + 1
    info[2] = stamp
    ntouched = 0
    tside = np.empty(touched.shape[0], np.int8)
    for q in range(nparticles):
        if not affected[q]:
            continue
        for j in range(plen[q]):
            v = plist[q, j]
            if vstamp[v] == stamp:
                continue
            vstamp[v] = stamp
            if vm_n[v] == 0:
                continue  # no face draws it any more
            sv = _side(v, pos_v, hist, lip_dir, lip_stroke, stroke)
            touched[ntouched] = v
            tside[ntouched] = sv
            ntouched += 1
            for k in range(vm_n[v]):
                p = vm_part[v, k]
                if not affected[p]:
                    continue
                if sv > 0:
                    nplus[p] += 1
                elif sv < 0:
                    nminus[p] += 1
    # 5. a particle with members on both sides keeps its larger side. If the smaller side is a real part of
    # it (a quarter or more), that side becomes a new particle, so the particle splits in two as in the seed;
    # members on the cut plane itself (a slit's closed ends, where the sides still join) stay in both. If it
    # is only a fringe (typically lip vertices that inherited the particles of the slit end they were split
    # from), those members just leave it, and a member left with no particle at all takes a new one.
    minority = np.zeros(nparticles, np.int64)
    real = np.zeros(nparticles, np.bool_)
    split_to = np.full(nparticles, -1, np.int64)
    disp = np.zeros((2 * nparticles, 3))
    high = p_high
    for p in range(nparticles):
        if not affected[p]:
            continue
        for a in range(3):
            disp[p, a] = p_pos[p, a] - p_rest[p, a]
        if nplus[p] == 0 or nminus[p] == 0:
            continue
        minority[p] = -1 if nminus[p] <= nplus[p] else 1
        real[p] = 4 * min(nplus[p], nminus[p]) >= nplus[p] + nminus[p]
        if real[p]:
            split_to[p] = _new_particle(p, high, p_alive, p_vel, p_mark, affected, disp)
            high += 1
    # 6. move members over, recount and re-centre every affected particle
    rest_sum = np.zeros((2 * nparticles, 3))
    cnt = np.zeros(2 * nparticles, np.int64)
    drop = np.zeros(ncol, np.bool_)
    widest = 0
    for t in range(ntouched):
        v = touched[t]
        k0 = vm_n[v]
        sv = tside[t]
        changed = False
        ndrop = 0
        best = -1
        for k in range(k0):
            drop[k] = False
            p = vm_part[v, k]
            if not affected[p] or p >= nparticles or minority[p] == 0:
                continue
            if real[p]:
                if sv == minority[p]:
                    vm_part[v, k] = split_to[p]
                    changed = True
                elif sv == 0 and vm_n[v] < ncol:
                    vm_part[v, vm_n[v]] = split_to[p]
                    vm_raw[v, vm_n[v]] = vm_raw[v, k]
                    vm_n[v] += 1
                    changed = True
            elif sv == minority[p]:
                drop[k] = True
                ndrop += 1
                if best < 0 or vm_raw[v, k] > vm_raw[v, best]:
                    best = k
        if ndrop > 0 and ndrop == vm_n[v]:
            # it would be left with no particle: keep the strongest as a new particle of its own side
            p = vm_part[v, best]
            if split_to[p] < 0:
                split_to[p] = _new_particle(p, high, p_alive, p_vel, p_mark, affected, disp)
                high += 1
            vm_part[v, best] = split_to[p]
            drop[best] = False
            ndrop -= 1
            changed = True
        if ndrop > 0:
            j = 0
            for k in range(vm_n[v]):
                if k < k0 and drop[k]:
                    continue
                vm_part[v, j] = vm_part[v, k]
                vm_raw[v, j] = vm_raw[v, k]
                j += 1
            vm_n[v] = j
            changed = True
        if changed:
            _set_weights(vm_raw, vm_w, vm_n, v)
        for k in range(vm_n[v]):
            p = vm_part[v, k]
            if affected[p]:
                cnt[p] += 1
                for a in range(3):
                    rest_sum[p, a] += rest_v[v, a]
        if vm_n[v] > widest:
            widest = vm_n[v]
    for p in range(high):
        if not affected[p]:
            continue
        p_count[p] = cnt[p]
        if cnt[p] == 0:
            p_alive[p] = False  # retired: no vertex left
            continue
        for a in range(3):
            p_rest[p, a] = rest_sum[p, a] / cnt[p]
            p_pos[p, a] = p_rest[p, a] + disp[p, a]
    # the member lists of every affected particle, afresh
    for p in range(high):
        if affected[p]:
            plen[p] = 0
    longest = 0
    for t in range(ntouched):
        v = touched[t]
        for k in range(vm_n[v]):
            p = vm_part[v, k]
            if affected[p]:
                plist[p, plen[p]] = v
                plen[p] += 1
                if plen[p] > longest:
                    longest = plen[p]
    if longest > info[3]:
        info[3] = longest
    info[0] = ntouched
    info[1] = widest  # among the touched vertices: the only ones whose membership can have grown
    return high


# ----------------------------------------------------------------------------------------------------------
# One physics step.


@njit(cache=True, nogil=True)
def physics_step(dt, stiffness, damping, coupling, iterations, npart, p_rest, p_pos, p_vel, p_alive, p_kin, p_target,
                 hold_v, hold_at, pairs, pair_len, npairs, spheres, nvert, rest_v, vm_part, vm_n, vm_w, out_pos,
                 scratch, p_mark, drift):
    """Advance the particles ``[0, npart)`` by ``dt`` and blend the vertices; returns the largest particle speed.

    Held vertices ``hold_v`` must reach ``hold_at``: their particles become kinematic (for this step) and move
    by what the vertex still lacks, so it lands exactly there. Every other particle: implicit Euler of the
    spring to its rest position (stiffness k, damping c), v' = (v - dt k (x - r)) / (1 + dt c + dt^2 k),
    predicted x* = x + dt v'. Then ``iterations`` rounds of position-based projection: every coupling pair
    (the first ``npairs`` rows) back toward its rest distance with strength ``coupling``, and vertices out of
    every sphere (centre x, y, z, radius per row), each vertex's correction shared by its particles by blend
    weight. The velocity becomes (x* - x) / dt. Every vertex slot referenced by a live face is then rest +
    the weight-blended displacement of its particles.

    ``drift[0]`` becomes the largest distance any particle's displacement has moved from ``p_mark`` (its
    displacement when the tear engine's grid was last rebuilt), if that is larger than it was: a bound on how
    far any vertex has moved since, because a vertex's displacement is a convex blend of its particles'.

    ``scratch`` is float64 (particle capacity, 4)."""
    for p in range(npart):
        p_kin[p] = False
    for g in range(hold_v.shape[0]):
        v = hold_v[g]
        for k in range(vm_n[v]):
            p = vm_part[v, k]
            p_kin[p] = True
            for a in range(3):
                p_target[p, a] = p_pos[p, a] + hold_at[g, a] - out_pos[v, a]
    pred = np.empty((npart, 3))
    denom = 1.0 + dt * damping + dt * dt * stiffness
    for p in range(npart):
        if not p_alive[p]:
            continue
        if p_kin[p]:
            for a in range(3):
                pred[p, a] = p_target[p, a]
            continue
        for a in range(3):
            v = (p_vel[p, a] - dt * stiffness * (p_pos[p, a] - p_rest[p, a])) / denom
            pred[p, a] = p_pos[p, a] + dt * v
    # each round's strength so that the whole step's stiffness does not depend on the round count
    k_round = 1.0 - (1.0 - coupling) ** (1.0 / iterations) if coupling < 1.0 else 1.0
    # vertices near a sphere, found once per step from where they were drawn last
    ncand = 0
    cand = np.empty(0, np.int64)
    if spheres.shape[0] > 0:
        lo = np.empty(3)
        hi = np.empty(3)
        for a in range(3):
            lo[a] = np.min(spheres[:, a] - 2.0 * spheres[:, 3])
            hi[a] = np.max(spheres[:, a] + 2.0 * spheres[:, 3])
        mark = np.zeros(nvert, np.bool_)
        for v in range(nvert):
            if vm_n[v] == 0:
                continue
            if (out_pos[v, 0] < lo[0] or out_pos[v, 0] > hi[0] or out_pos[v, 1] < lo[1] or out_pos[v, 1] > hi[1]
                    or out_pos[v, 2] < lo[2] or out_pos[v, 2] > hi[2]):
                continue
            for s in range(spheres.shape[0]):
                dx = out_pos[v, 0] - spheres[s, 0]
                dy = out_pos[v, 1] - spheres[s, 1]
                dz = out_pos[v, 2] - spheres[s, 2]
                reach = 2.0 * spheres[s, 3]
                if dx * dx + dy * dy + dz * dz <= reach * reach:
                    mark[v] = True
                    ncand += 1
                    break
        cand = np.empty(ncand, np.int64)
        j = 0
        for v in range(nvert):
            if mark[v]:
                cand[j] = v
                j += 1
    x = np.empty(3)
    for _ in range(iterations):
        for c in range(npairs):
            a = pairs[c, 0]
            b = pairs[c, 1]
            wa = 0.0 if p_kin[a] else 1.0
            wb = 0.0 if p_kin[b] else 1.0
            if wa + wb == 0.0:
                continue
            dx = pred[a, 0] - pred[b, 0]
            dy = pred[a, 1] - pred[b, 1]
            dz = pred[a, 2] - pred[b, 2]
            dist = np.sqrt(dx * dx + dy * dy + dz * dz)
            if dist <= 1e-300:
                continue
            corr = k_round * (dist - pair_len[c]) / (dist * (wa + wb))
            pred[a, 0] -= wa * corr * dx
            pred[a, 1] -= wa * corr * dy
            pred[a, 2] -= wa * corr * dz
            pred[b, 0] += wb * corr * dx
            pred[b, 1] += wb * corr * dy
            pred[b, 2] += wb * corr * dz
        if ncand == 0:
            continue
        for p in range(npart):
            for a in range(4):
                scratch[p, a] = 0.0
        for j in range(ncand):
            v = cand[j]
            for a in range(3):
                x[a] = rest_v[v, a]
            for k in range(vm_n[v]):
                p = vm_part[v, k]
                w = vm_w[v, k]
                for a in range(3):
                    x[a] += w * (pred[p, a] - p_rest[p, a])
            for s in range(spheres.shape[0]):
                dx = x[0] - spheres[s, 0]
                dy = x[1] - spheres[s, 1]
                dz = x[2] - spheres[s, 2]
                dist = np.sqrt(dx * dx + dy * dy + dz * dz)
                r = spheres[s, 3]
                if dist >= r or dist <= 1e-300:
                    continue
                push = (r - dist) / dist
                for k in range(vm_n[v]):
                    p = vm_part[v, k]
                    w = vm_w[v, k]
                    scratch[p, 0] += w * push * dx
                    scratch[p, 1] += w * push * dy
                    scratch[p, 2] += w * push * dz
                    scratch[p, 3] += w
        for p in range(npart):
            if scratch[p, 3] > 0.0 and not p_kin[p]:
                for a in range(3):
                    pred[p, a] += scratch[p, a] / scratch[p, 3]
    vmax2 = 0.0
    inv_dt = 1.0 / dt
    for p in range(npart):
        if not p_alive[p]:
            continue
        s2 = 0.0
        for a in range(3):
            v = (pred[p, a] - p_pos[p, a]) * inv_dt
            p_vel[p, a] = v
            p_pos[p, a] = pred[p, a]
            s2 += v * v
        if s2 > vmax2:
            vmax2 = s2
    m2 = drift[0] * drift[0]
    for p in range(npart):
        if not p_alive[p]:
            continue
        dx = p_pos[p, 0] - p_rest[p, 0] - p_mark[p, 0]
        dy = p_pos[p, 1] - p_rest[p, 1] - p_mark[p, 1]
        dz = p_pos[p, 2] - p_rest[p, 2] - p_mark[p, 2]
        if dx * dx + dy * dy + dz * dz > m2:
            m2 = dx * dx + dy * dy + dz * dz
    drift[0] = np.sqrt(m2)
    blend(nvert, rest_v, vm_part, vm_n, vm_w, p_pos[:npart], p_rest[:npart], out_pos)
    return np.sqrt(vmax2)


@njit(cache=True, nogil=True, fastmath=True)
def blend(nvert, rest_v, vm_part, vm_n, vm_w, p_pos, p_rest, out_pos):
    """Every drawn vertex at its rest position plus the weight-blended displacement of its particles (a vertex
    no face draws has left its particles, so ``vm_n`` is 0 for it and it keeps its position)."""
    disp = p_pos - p_rest
    for v in range(nvert):
        k = vm_n[v]
        if k == 0:
            continue
        x0 = rest_v[v, 0]
        x1 = rest_v[v, 1]
        x2 = rest_v[v, 2]
        for j in range(k):
            p = vm_part[v, j]
            w = vm_w[v, j]
            x0 += w * disp[p, 0]
            x1 += w * disp[p, 1]
            x2 += w * disp[p, 2]
        out_pos[v, 0] = x0
        out_pos[v, 1] = x1
        out_pos[v, 2] = x2


@njit(cache=True, nogil=True)
def follow_rest(nvert, new_rest, rest_v, plist, plen, p_high, p_alive, p_rest, p_pos):
    """The rest shape moved (an animation posed it): every vertex takes its new rest position and every live
    particle its members' new rest centroid, its position moving by as much, so its deformation rides along."""
    for v in range(nvert):
        for a in range(3):
            rest_v[v, a] = new_rest[v, a]
    for p in range(p_high):
        if not p_alive[p] or plen[p] == 0:
            continue
        c0 = c1 = c2 = 0.0
        for j in range(plen[p]):
            v = plist[p, j]
            c0 += rest_v[v, 0]
            c1 += rest_v[v, 1]
            c2 += rest_v[v, 2]
        k = plen[p]
        d0, d1, d2 = c0 / k - p_rest[p, 0], c1 / k - p_rest[p, 1], c2 / k - p_rest[p, 2]
        p_rest[p, 0] += d0
        p_rest[p, 1] += d1
        p_rest[p, 2] += d2
        p_pos[p, 0] += d0
        p_pos[p, 1] += d1
        p_pos[p, 2] += d2
