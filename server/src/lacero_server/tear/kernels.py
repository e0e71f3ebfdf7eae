"""Numba kernels of one tear step.

A tear step is a list of *cut pieces*. A piece is a plane ``n . x = d`` (``n`` unit length) bounded by a
convex region given as half-spaces ``c . x <= e`` (``c`` unit length). A width-0 tear has one piece: the
plane swept by the blade between two samples, bounded by the swept quad. A destructive tear of width ``w``
has the faces of the gap's box as pieces (the slab's two sides, its end caps, and its sides along the blade
tip's and end's paths), plus the boxes whose inside is removed.

The step works on a *local mesh*: a copy of the candidate faces (those whose bounding box meets the step's
region). Pieces are applied one after the other, each with the same elementary, always-valid operations:

1. signed distances ``s = n . x - d`` of the local vertices, snapped to 0 within a tolerance, also where an
   edge crossing would fall within a tolerance of a vertex (no slivers);
2. one crossing point per undirected local edge whose ends have strictly opposite signs and whose crossing
   lies inside the region (shared by both faces of the edge: no T-junction);
3. per face, the chord where the plane meets it, clipped by the region: its ends are vertices on the plane,
   edge crossings, or points inside the face where the region ends (the blade's first or last position);
4. edge crossings split their edge (both faces), inner points split their face into three (or snap to a
   nearby vertex or edge of the sub-face they fall in); then every chord is made a chain of mesh edges,
   walking across faces when a chord is not an edge yet, and the chain's edges are marked cut.

Uncut diagonals inside one input face are then flipped where that widens the smallest angle, and where no
triangulation of the vertices there avoids a thin face, a Steiner point inside that face is fanned to the
polygon of faces around it (see "Steiner points" below), or one on its long edge splits both faces there (see
"caps" below), or a point the step made just beyond a snap from a long edge is moved onto it ("apexes"), or
points on both sides of a strip left of a thin face are joined across ("needles").

Width 0 then splits every vertex on a cut edge into one copy per fan of faces that the cut separates:
interior points of the tear get one vertex per side, its end points stay single (a slit closed at its
ends), and an existing tear's boundary separates fans by itself, so restarting on or crossing a tear needs no
special case. Width > 0 removes the faces whose centroid lies inside a box instead.

Last, a point an earlier step left on a straight stretch of a lip (where one step ended and the next began)
is dropped, and the polygon around it triangulated anew (see "Straight lips" below): a stroke torn in many
small steps then has the points of one torn in a single step.

Every new face keeps the face of the input it came from (its *root*) and the barycentric coordinates of its
corners with respect to that root's corners, so all per-corner attributes are interpolated afterwards with
the same coordinates as the positions.

Kernels take arrays and scalars only, allocate once per call, never raise, and return counts (negative on a
full buffer, so the caller can grow it and call again).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Status codes returned by plan_step in counts[STATUS].
OK = 0
FULL_FACES = -1
FULL_VERTICES = -2
FULL_CUTS = -3

# Indices into the counts array returned by plan_step.
N_NEW_VERTICES = 0
N_FACES_OUT = 1
N_REMOVED = 2
N_LIPS = 3
N_DEFECTS = 4
STATUS = 5
N_COUNTS = 6

_MAX_WALK = 64


# ----------------------------------------------------------------------------------------------------------
# Small geometry helpers.


@njit(cache=True, nogil=True)
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, nogil=True)
def _snap_dist(length, snap_base, snap_rel, snap_cap):
    """Snap distance for a feature of the given local length."""
    d = snap_rel * length
    if d < snap_base:
        d = snap_base
    if d > snap_cap:
        d = snap_cap
    return d


@njit(cache=True, nogil=True)
def _barycentric(p, a, b, c, out):
    """Barycentric coordinates of p projected on triangle abc; returns False if the triangle is degenerate."""
    v0x = b[0] - a[0]
    v0y = b[1] - a[1]
    v0z = b[2] - a[2]
    v1x = c[0] - a[0]
    v1y = c[1] - a[1]
    v1z = c[2] - a[2]
    v2x = p[0] - a[0]
    v2y = p[1] - a[1]
    v2z = p[2] - a[2]
    d00 = v0x * v0x + v0y * v0y + v0z * v0z
    d01 = v0x * v1x + v0y * v1y + v0z * v1z
    d11 = v1x * v1x + v1y * v1y + v1z * v1z
    d20 = v2x * v0x + v2y * v0y + v2z * v0z
    d21 = v2x * v1x + v2y * v1y + v2z * v1z
    den = d00 * d11 - d01 * d01
    if den <= 1e-300:
        return False
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out[0] = 1.0 - v - w
    out[1] = v
    out[2] = w
    return True


@njit(cache=True, nogil=True)
def _outside(b):
    """How far barycentric coordinates b lie outside their triangle: the most negative one, negated (<= 0:
    inside)."""
    return max(-b[0], max(-b[1], -b[2]))


@njit(cache=True, nogil=True)
def _beyond(b):
    """How far barycentric coordinates b lie outside [0, 1], on either side (<= 0: inside)."""
    return max(_outside(b), max(b[0], max(b[1], b[2])) - 1.0)


@njit(cache=True, nogil=True)
def _point_segment_dist(p, a, b):
    ab0 = b[0] - a[0]
    ab1 = b[1] - a[1]
    ab2 = b[2] - a[2]
    den = ab0 * ab0 + ab1 * ab1 + ab2 * ab2
    t = 0.0
    if den > 0.0:
        t = ((p[0] - a[0]) * ab0 + (p[1] - a[1]) * ab1 + (p[2] - a[2]) * ab2) / den
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
    q0 = a[0] + t * ab0 - p[0]
    q1 = a[1] + t * ab1 - p[1]
    q2 = a[2] + t * ab2 - p[2]
    return np.sqrt(q0 * q0 + q1 * q1 + q2 * q2), t


@njit(cache=True, nogil=True)
def _pt(pos, i):
    """Row i of ``pos`` as a tuple, for the small helpers here (they index points either way): unlike a row
    view, it needs no reference counting, which costs more than their arithmetic where they are called often."""
    return pos[i, 0], pos[i, 1], pos[i, 2]


@njit(cache=True, nogil=True)
def _dist(a, b):
    x = a[0] - b[0]
    y = a[1] - b[1]
    z = a[2] - b[2]
    return np.sqrt(x * x + y * y + z * z)


# ----------------------------------------------------------------------------------------------------------
# The local mesh: elementary operations. State lives in arrays; cnt[0] = vertex count, cnt[1] = face count.


@njit(cache=True, nogil=True)
def _face_edge_slot(lf_v, f, a, b):
    """Corner i of face f such that edge (corner i, corner i+1) is {a, b}; -1 if f has no such edge."""
    for i in range(3):
        u = lf_v[f, i]
        w = lf_v[f, (i + 1) % 3]
        if (u == a and w == b) or (u == b and w == a):
            return i
    return -1


@njit(cache=True, nogil=True)
def _opposite(lf_v, f, x):
    """The corner of face f at vertex x and the next two corners' vertices (the edge opposite x, in the face's
    order); corner -1 if x is not one of f's corners."""
    for i in range(3):
        if lf_v[f, i] == x:
            return i, lf_v[f, (i + 1) % 3], lf_v[f, (i + 2) % 3]
    return -1, -1, -1


@njit(cache=True, nogil=True)
def _has_edge(lf_v, lf_alive, nlf, a, b):
    for f in range(nlf):
        if lf_alive[f] and _face_edge_slot(lf_v, f, a, b) >= 0:
            return True
    return False


@njit(cache=True, nogil=True)
def _new_vertex(lv_pos, lv_glob, cnt, x):
    k = cnt[0]
    if k >= lv_pos.shape[0]:
        return -1
    lv_pos[k, 0] = x[0]
    lv_pos[k, 1] = x[1]
    lv_pos[k, 2] = x[2]
    lv_glob[k] = -1
    cnt[0] = k + 1
    return k


@njit(cache=True, nogil=True)
def _new_face(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, src, v0, v1, v2):
    g = cnt[1]
    if g >= lf_v.shape[0]:
        return -1
    lf_v[g, 0] = v0
    lf_v[g, 1] = v1
    lf_v[g, 2] = v2
    lf_alive[g] = True
    lf_root[g] = lf_root[src]
    lf_tag[g] = lf_tag[src]
    lf_changed[g] = True
    cnt[1] = g + 1
    return g


@njit(cache=True, nogil=True)
def _split_edge(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, a, b, t):
    """Insert a vertex on edge {a, b} at parameter t from a; split every face on the edge. Returns its id."""
    xv = _edge_vertex(lv_pos, lv_glob, cnt, a, b, t)
    if xv < 0:
        return -2
    nlf = cnt[1]
    for f in range(nlf):
        if not lf_alive[f]:
            continue
        i = _face_edge_slot(lf_v, f, a, b)
        # (the call only for a face on the edge: passing the arrays costs more than the test)
        if i >= 0 and _split_at(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, f, i, a, xv, t) < 0:
            return -1
    return xv


@njit(cache=True, nogil=True)
def _split_edge_of(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, fs, nfs, a, b, t):
    """_split_edge when the caller knows the faces on the edge: ``fs[:nfs]``, all of them, in increasing order
    (so the faces are split, and new ones made, in the same order)."""
    xv = _edge_vertex(lv_pos, lv_glob, cnt, a, b, t)
    if xv < 0:
        return -2
    for j in range(nfs):
        f = fs[j]
        if _split_at(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, f, _face_edge_slot(lf_v, f, a, b), a,
                     xv, t) < 0:
            return -1
    return xv


@njit(cache=True, nogil=True)
def _edge_vertex(lv_pos, lv_glob, cnt, a, b, t):
    """A new vertex on edge {a, b} at parameter t from a (as _new_vertex, written in place: no allocation);
    -1 on a full buffer."""
    k = cnt[0]
    if k >= lv_pos.shape[0]:
        return -1
    for c in range(3):
        lv_pos[k, c] = lv_pos[a, c] + t * (lv_pos[b, c] - lv_pos[a, c])
    lv_glob[k] = -1
    cnt[0] = k + 1
    return k


@njit(cache=True, nogil=True)
def _split_at(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, f, i, a, xv, t):
    """Split face f at vertex xv on its edge from corner i (as _face_edge_slot finds it), at parameter t from a,
    one end of the edge. Returns the new face, or -1 on a full buffer."""
    i1 = (i + 1) % 3
    i2 = (i + 2) % 3
    v1 = lf_v[f, i1]
    v2 = lf_v[f, i2]
    tt = t if lf_v[f, i] == a else 1.0 - t
    g = _new_face(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, f, xv, v1, v2)
    if g < 0:
        return -1
    # face f keeps corners i and i2; its corner i1 becomes x (coordinate by coordinate: each is read before
    # it is overwritten)
    for k in range(3):
        bx = (1.0 - tt) * lf_bary[f, i, k] + tt * lf_bary[f, i1, k]
        lf_bary[g, 0, k] = bx
        lf_bary[g, 1, k] = lf_bary[f, i1, k]
        lf_bary[g, 2, k] = lf_bary[f, i2, k]
        lf_bary[f, i1, k] = bx
    lf_v[f, i1] = xv
    lf_changed[f] = True
    return g


@njit(cache=True, nogil=True)
def _split_face(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, f, x, lam):
    """Insert x (barycentric lam in face f) and split f into three faces. Returns the new vertex id."""
    xv = _new_vertex(lv_pos, lv_glob, cnt, x)
    if xv < 0:
        return -2
    bx = np.zeros(3)
    for i in range(3):
        for k in range(3):
            bx[k] += lam[i] * lf_bary[f, i, k]
    v0 = lf_v[f, 0]
    v1 = lf_v[f, 1]
    v2 = lf_v[f, 2]
    g1 = _new_face(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, f, v1, v2, xv)
    g2 = _new_face(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, f, v2, v0, xv)
    if g1 < 0 or g2 < 0:
        return -1
    for k in range(3):
        lf_bary[g1, 0, k] = lf_bary[f, 1, k]
        lf_bary[g1, 1, k] = lf_bary[f, 2, k]
        lf_bary[g1, 2, k] = bx[k]
        lf_bary[g2, 0, k] = lf_bary[f, 2, k]
        lf_bary[g2, 1, k] = lf_bary[f, 0, k]
        lf_bary[g2, 2, k] = bx[k]
    lf_v[f, 2] = xv
    for k in range(3):
        lf_bary[f, 2, k] = bx[k]
    lf_changed[f] = True
    return xv


# ----------------------------------------------------------------------------------------------------------
# One cut piece on the local mesh.


@njit(cache=True, nogil=True)
def _region_violation(x, cons, ncons):
    """Largest violation max(c . x - e) over the region's half-spaces (<= 0 inside)."""
    worst = -1e300
    for j in range(ncons):
        v = cons[j, 0] * x[0] + cons[j, 1] * x[1] + cons[j, 2] * x[2] - cons[j, 3]
        if v > worst:
            worst = v
    return worst


@njit(cache=True, nogil=True)
def _clip_segment(x1, x2, cons, ncons):
    """Parameter interval [u0, u1] of segment x1 + u (x2 - x1) inside the region (u0 > u1 when empty), and
    the half-spaces that set each end (-1 where the segment's own end is inside)."""
    u0 = 0.0
    u1 = 1.0
    j0 = -1
    j1 = -1
    for j in range(ncons):
        f1 = cons[j, 0] * x1[0] + cons[j, 1] * x1[1] + cons[j, 2] * x1[2] - cons[j, 3]
        f2 = cons[j, 0] * x2[0] + cons[j, 1] * x2[1] + cons[j, 2] * x2[2] - cons[j, 3]
        if f1 > 0.0 and f2 > 0.0:
            return 1.0, 0.0, -1, -1
        if f1 <= 0.0 and f2 <= 0.0:
            continue
        u = f1 / (f1 - f2)
        if f1 > 0.0:
            if u > u0:
                u0 = u
                j0 = j
        else:
            if u < u1:
                u1 = u
                j1 = j
    return u0, u1, j0, j1


@njit(cache=True, nogil=True)
def _add_cut(cut, ncut_box, a, b, piece):
    """Record edge (a, b) of ``piece`` as cut; False if the buffer is full."""
    k = ncut_box[0]
    if k >= cut.shape[0]:
        return False
    cut[k, 0] = a
    cut[k, 1] = b
    cut[k, 2] = piece
    ncut_box[0] = k + 1
    return True


@njit(cache=True, nogil=True)
def _walk_chord(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                p, q, plane, snap_base, snap_rel, snap_cap, cut, piece, ncut_box):
    """Make the straight chord p -> q (lying on the plane) a chain of edges and mark them cut.

    Returns 0 on success, 1 if the walk gave up (a defect: that part of the chord is left uncut), or a
    negative code if a buffer is full.
    """
    # The chord's ends were snapped onto vertices up to a snap off the plane: walk the plane through both ends
    # that is nearest the piece's (its normal tilted in the plane of n and q - p), or the walk can find no edge
    # ahead of an end that lies off the plane.
    ex = lv_pos[q, 0] - lv_pos[p, 0]
    ey = lv_pos[q, 1] - lv_pos[p, 1]
    ez = lv_pos[q, 2] - lv_pos[p, 2]
    ee = ex * ex + ey * ey + ez * ez
    c = (plane[0] * ex + plane[1] * ey + plane[2] * ez) / ee if ee > 0.0 else 0.0
    n0 = plane[0] - c * ex
    n1 = plane[1] - c * ey
    n2 = plane[2] - c * ez
    ln = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if ln <= 0.5:  # the chord far from the plane's direction: keep the plane
        n0 = plane[0]
        n1 = plane[1]
        n2 = plane[2]
        ln = 1.0
    n0 /= ln
    n1 /= ln
    n2 /= ln
    nd = n0 * lv_pos[p, 0] + n1 * lv_pos[p, 1] + n2 * lv_pos[p, 2]
    cur = p
    for _ in range(_MAX_WALK):
        if cur == q:
            return 0
        nlf = cnt[1]
        if _has_edge(lf_v, lf_alive, nlf, cur, q):
            return 0 if _add_cut(cut, ncut_box, cur, q, piece) else FULL_CUTS
        # Find the face around cur whose opposite edge the chord leaves through.
        dq = np.empty(3)
        for k in range(3):
            dq[k] = lv_pos[q, k] - lv_pos[cur, k]
        lq = np.sqrt(_dot(dq, dq))
        best_f = -1
        best_i = -1
        best_t = 0.0
        best_score = -1e300
        for f in range(nlf):
            if not lf_alive[f]:
                continue
            ic, u, w = _opposite(lf_v, f, cur)
            if ic < 0:
                continue
            su = n0 * lv_pos[u, 0] + n1 * lv_pos[u, 1] + n2 * lv_pos[u, 2] - nd
            sw = n0 * lv_pos[w, 0] + n1 * lv_pos[w, 1] + n2 * lv_pos[w, 2] - nd
            if su * sw > 0.0:
                continue
            if su == sw:
                continue
            t = su / (su - sw)
            # Direction check: the crossing must lie ahead of cur, toward q.
            ahead = 0.0
            for k in range(3):
                ahead += (lv_pos[u, k] + t * (lv_pos[w, k] - lv_pos[u, k]) - lv_pos[cur, k]) * dq[k]
            if ahead <= 0.0:
                continue
            score = ahead / (lq + 1e-300)
            if score > best_score:
                best_score = score
                best_f = f
                best_i = (ic + 1) % 3
                best_t = t
        if best_f < 0:
            return 1
        u = lf_v[best_f, best_i]
        w = lf_v[best_f, (best_i + 1) % 3]
        elen = _dist(lv_pos[u], lv_pos[w])
        sd = _snap_dist(elen, snap_base, snap_rel, snap_cap)
        if best_t * elen < sd:
            nxt = u
        elif (1.0 - best_t) * elen < sd:
            nxt = w
        else:
            nxt = _split_edge(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                              u, w, best_t)
            if nxt == -1:
                return FULL_FACES
            if nxt == -2:
                return FULL_VERTICES
        if not _add_cut(cut, ncut_box, cur, nxt, piece):
            return FULL_CUTS
        cur = nxt
    return 1


@njit(cache=True, nogil=True)
def _apply_piece(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                 plane, cons, ncons, snap_base, snap_rel, snap_cap, snap_plane,
                 cut, piece, ncut_box, s):
    """Cut the local mesh along one piece. Returns the number of defects, or a negative status."""
    nlv = cnt[0]
    nlf = cnt[1]
    # 1. Signed distances, snapped to the plane.
    lo = 1e300
    hi = -1e300
    for v in range(nlv):
        sv = plane[0] * lv_pos[v, 0] + plane[1] * lv_pos[v, 1] + plane[2] * lv_pos[v, 2] - plane[3]
        if abs(sv) < snap_plane:
            sv = 0.0
        s[v] = sv
        lo = min(lo, sv)
        hi = max(hi, sv)
    if lo > 0.0 or hi < 0.0:
        return 0  # the plane misses the local mesh (the box's tip side, say, where the tip runs outside it)
    for f in range(nlf):
        if not lf_alive[f]:
            continue
        for i in range(3):
            a = lf_v[f, i]
            b = lf_v[f, (i + 1) % 3]
            if s[a] * s[b] < 0.0:
                t = s[a] / (s[a] - s[b])
                elen = _dist(lv_pos[a], lv_pos[b])
                sd = _snap_dist(elen, snap_base, snap_rel, snap_cap)
                if t * elen < sd:
                    s[a] = 0.0
                elif (1.0 - t) * elen < sd:
                    s[b] = 0.0
    for f in range(nlf):
        lf_tag[f] = f

    # 2./3. Chords per face. Each chord end is (kind, a, b, t, x): kind 0 = vertex a, 1 = edge {a,b} at t
    # from a, 2 = inner point x of face f.
    max_chords = nlf
    ch_kind = np.zeros((max_chords, 2), np.int64)
    ch_a = np.zeros((max_chords, 2), np.int64)
    ch_b = np.zeros((max_chords, 2), np.int64)
    ch_t = np.zeros((max_chords, 2))
    ch_x = np.zeros((max_chords, 2, 3))
    ch_face = np.zeros(max_chords, np.int64)
    ch_con = np.full((max_chords, 2), -1, np.int64)
    nch = 0
    x1 = np.empty(3)
    x2 = np.empty(3)
    pk = np.zeros(2, np.int64)
    pa = np.zeros(2, np.int64)
    pb = np.zeros(2, np.int64)
    pt = np.zeros(2)
    for f in range(nlf):
        if not lf_alive[f]:
            continue
        npts = 0
        nzero = 0
        for i in range(3):
            if s[lf_v[f, i]] == 0.0:
                nzero += 1
        if nzero == 3:
            continue  # face lies in the plane: its edges are cut by its neighbours, if at all.
        for i in range(3):
            a = lf_v[f, i]
            b = lf_v[f, (i + 1) % 3]
            if s[a] == 0.0:
                if npts < 2:
                    pk[npts] = 0
                    pa[npts] = a
                    pb[npts] = a
                    pt[npts] = 0.0
                npts += 1
            elif s[a] * s[b] < 0.0:
                if npts < 2:
                    pk[npts] = 1
                    # canonical edge orientation so both faces compute the same point
                    if a < b:
                        pa[npts] = a
                        pb[npts] = b
                        pt[npts] = s[a] / (s[a] - s[b])
                    else:
                        pa[npts] = b
                        pb[npts] = a
                        pt[npts] = s[b] / (s[b] - s[a])
                npts += 1
        if npts != 2:
            continue
        for j in range(2):
            xa = lv_pos[pa[j]]
            xb = lv_pos[pb[j]]
            for k in range(3):
                v = xa[k] + pt[j] * (xb[k] - xa[k])
                if j == 0:
                    x1[k] = v
                else:
                    x2[k] = v
        seg = _dist(x1, x2)
        if seg <= 0.0:
            continue
        u0, u1, j0, j1 = _clip_segment(x1, x2, cons, ncons)
        if u1 - u0 <= 0.0:
            continue
        # A short chord where the region ends (the blade's first or last position) is dropped: that ends the
        # tear within the cap, at a vertex the next step starts from. A short chord across a thin face between
        # two edge crossings (a Steiner fan's face, say) is kept: its crossings are made for the neighbouring
        # faces' chords anyway. Without it, a width-0 cut would have a gap there, a bridge between the lips;
        # a destructive one would leave the long thin face whole, kept by its centroid, reaching back into the
        # gap along its whole length (and, step after step, a fragment floating inside it).
        if (u1 - u0) * seg < snap_cap and (j0 >= 0 or j1 >= 0):
            continue
        c = nch
        nch += 1
        ch_face[c] = f
        for j in range(2):
            u = u0 if j == 0 else u1
            off = u * seg if j == 0 else (1.0 - u) * seg
            if off < snap_cap:
                ch_kind[c, j] = pk[j]
                ch_a[c, j] = pa[j]
                ch_b[c, j] = pb[j]
                ch_t[c, j] = pt[j]
            else:
                ch_kind[c, j] = 2
                ch_con[c, j] = j0 if j == 0 else j1
                for k in range(3):
                    ch_x[c, j, k] = x1[k] + u * (x2[k] - x1[k])

    # 4a. Edge crossings: one vertex per undirected edge, splitting both faces.
    ends = np.full((nch, 2), -1, np.int64)
    for c in range(nch):
        for j in range(2):
            if ch_kind[c, j] == 0:
                ends[c, j] = ch_a[c, j]
    for c in range(nch):
        for j in range(2):
            if ch_kind[c, j] != 1 or ends[c, j] >= 0:
                continue
            a = ch_a[c, j]
            b = ch_b[c, j]
            xv = _split_edge(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                             a, b, ch_t[c, j])
            if xv == -1:
                return FULL_FACES
            if xv == -2:
                return FULL_VERTICES
            # the same edge may end other chords (the neighbour face's): share the vertex.
            for c2 in range(c, nch):
                for j2 in range(2):
                    if ch_kind[c2, j2] == 1 and ch_a[c2, j2] == a and ch_b[c2, j2] == b:
                        ends[c2, j2] = xv
    # 4b. Inner points: locate the sub-face of the chord's face that holds the point; snap or split.
    lam = np.empty(3)
    for c in range(nch):
        for j in range(2):
            if ch_kind[c, j] != 2:
                continue
            x = ch_x[c, j]
            best_f = -1
            best_min = -1e300
            nlf = cnt[1]
            for g in range(nlf):
                if not lf_alive[g] or lf_tag[g] != ch_face[c]:
                    continue
                if not _barycentric(x, lv_pos[lf_v[g, 0]], lv_pos[lf_v[g, 1]], lv_pos[lf_v[g, 2]], lam):
                    continue
                m = min(lam[0], min(lam[1], lam[2]))
                if m > best_min:
                    best_min = m
                    best_f = g
            if best_f < 0:
                continue
            g = best_f
            # Snap to a corner or an edge of the sub-face, staying on the region boundary that ended the
            # chord, so that the next step (whose region starts on that boundary) continues from the vertex.
            inner_cap = 0.95 * snap_cap
            xv = -1
            for i in range(3):
                vi = lf_v[g, i]
                la = _dist(lv_pos[vi], lv_pos[lf_v[g, (i + 1) % 3]])
                lb = _dist(lv_pos[vi], lv_pos[lf_v[g, (i + 2) % 3]])
                sd = _snap_dist(min(la, lb), snap_base, snap_rel, inner_cap)
                if _dist(x, lv_pos[vi]) < sd:
                    xv = vi
                    break
            if xv < 0:
                jc = ch_con[c, j]
                for i in range(3):
                    a = lf_v[g, i]
                    b = lf_v[g, (i + 1) % 3]
                    elen = _dist(lv_pos[a], lv_pos[b])
                    sd = _snap_dist(elen, snap_base, snap_rel, inner_cap)
                    dd, t = _point_segment_dist(x, lv_pos[a], lv_pos[b])
                    if dd >= sd or not (0.0 < t < 1.0):
                        continue
                    if jc >= 0:  # slide along the boundary onto the edge
                        fa = _dot(cons[jc], lv_pos[a]) - cons[jc, 3]
                        fb = _dot(cons[jc], lv_pos[b]) - cons[jc, 3]
                        if fa * fb >= 0.0:
                            continue
                        t = fa / (fa - fb)
                        xe = np.empty(3)
                        for k in range(3):
                            xe[k] = lv_pos[a, k] + t * (lv_pos[b, k] - lv_pos[a, k])
                        if _dist(xe, x) >= sd:
                            continue
                    lmin = _snap_dist(elen, snap_base, snap_rel, snap_cap)
                    if t * elen < lmin or (1.0 - t) * elen < lmin:
                        continue
                    xv = _split_edge(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
                                     lf_changed, cnt, a, b, t)
                    if xv == -1:
                        return FULL_FACES
                    if xv == -2:
                        return FULL_VERTICES
                    break
            if xv < 0:
                _barycentric(x, lv_pos[lf_v[g, 0]], lv_pos[lf_v[g, 1]], lv_pos[lf_v[g, 2]], lam)
                xv = _split_face(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed,
                                 cnt, g, x, lam)
                if xv == -1:
                    return FULL_FACES
                if xv == -2:
                    return FULL_VERTICES
            ends[c, j] = xv
    # 4c. Chords become chains of cut edges.
    defects = 0
    for c in range(nch):
        p = ends[c, 0]
        q = ends[c, 1]
        if p < 0 or q < 0 or p == q:
            continue
        r = _walk_chord(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                        p, q, plane, snap_base, snap_rel, snap_cap, cut, piece, ncut_box)
        if r < 0:
            return r
        defects += r
    return defects


# ----------------------------------------------------------------------------------------------------------
# Quality: flip uncut diagonals inside one input face when that raises the smallest angle.


@njit(cache=True, nogil=True)
def _min_angle_cos(pa, pb, pc):
    """Largest cosine of the three angles of triangle abc (1.0 for a degenerate one)."""
    # each side's length once (a side's length is the same bits from either end: the differences only change
    # sign)
    lab = _dist(pa, pb)
    lbc = _dist(pb, pc)
    lca = _dist(pc, pa)
    if lab <= 0.0 or lbc <= 0.0 or lca <= 0.0:
        return 1.0
    worst = -1.0
    for i in range(3):
        if i == 0:
            o, p, q = pa, pb, pc
            nu, nv = lab, lca
        elif i == 1:
            o, p, q = pb, pc, pa
            nu, nv = lbc, lab
        else:
            o, p, q = pc, pa, pb
            nu, nv = lca, lbc
        u0 = p[0] - o[0]
        u1 = p[1] - o[1]
        u2 = p[2] - o[2]
        v0 = q[0] - o[0]
        v1 = q[1] - o[1]
        v2 = q[2] - o[2]
        c = (u0 * v0 + u1 * v1 + u2 * v2) / (nu * nv)
        if c > worst:
            worst = c
    return worst


@njit(cache=True, nogil=True)
def _normal(pa, pb, pc):
    u = pb - pa
    v = pc - pa
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


@njit(cache=True, nogil=True)
def _edge_corner(lf_v, h, u, v):
    """The corner of face h where its directed edge v -> u starts (the other side of an edge u -> v); -1 if h
    has no such edge."""
    for j in range(3):
        if lf_v[h, j] == v and lf_v[h, (j + 1) % 3] == u:
            return j
    return -1


@njit(cache=True, nogil=True)
def _partner(lf_v, lf_alive, head, nxt, root, u, v):
    """The alive face on ``root``'s chain (head/nxt) with directed edge v -> u, the other side of a face's edge
    u -> v, and the corner that edge starts at; (-1, -1) if there is none."""
    h = head[root]
    while h >= 0:
        if lf_alive[h]:
            j = _edge_corner(lf_v, h, u, v)
            if j >= 0:
                return h, j
        h = nxt[h]
    return -1, -1


@njit(cache=True, nogil=True)
def _cross(pa, pb, pc):
    """(pb - pa) x (pc - pa) as a tuple (no allocation, unlike _normal)."""
    return ((pb[1] - pa[1]) * (pc[2] - pa[2]) - (pb[2] - pa[2]) * (pc[1] - pa[1]),
            (pb[2] - pa[2]) * (pc[0] - pa[0]) - (pb[0] - pa[0]) * (pc[2] - pa[2]),
            (pb[0] - pa[0]) * (pc[1] - pa[1]) - (pb[1] - pa[1]) * (pc[0] - pa[0]))


@njit(cache=True, nogil=True)
def _flip_improves(pu, pv, pa, pb):
    """Whether flipping edge uv of faces (u, v, a) and (v, u, b) to ab keeps the surface (the quad is convex)
    and raises the smaller of their smallest angles."""
    n0 = _cross(pu, pv, pa)
    n1 = _cross(pu, pb, pa)
    n2 = _cross(pb, pv, pa)
    if n1[0] * n0[0] + n1[1] * n0[1] + n1[2] * n0[2] <= 0.0 or n2[0] * n0[0] + n2[1] * n0[1] + n2[2] * n0[2] <= 0.0:
        return False  # not convex: the flip would fold the surface
    lim = max(_min_angle_cos(pu, pv, pa), _min_angle_cos(pv, pu, pb)) - 1e-9
    # both new faces must be under it: the second is not needed when the first is not
    return _min_angle_cos(pu, pb, pa) < lim and _min_angle_cos(pb, pv, pa) < lim


@njit(cache=True, nogil=True)
def _flip(lf_v, lf_bary, f, i, g, jg):
    """Flip face f's edge u -> v (from its corner i) with face g (v -> u from its corner jg): f = (u, b, a) and
    g = (b, v, a), where a and b are the faces' third corners; barycentric coordinates go with the corners."""
    u = lf_v[f, i]
    v = lf_v[f, (i + 1) % 3]
    a = lf_v[f, (i + 2) % 3]
    b = lf_v[g, (jg + 2) % 3]
    for k in range(3):
        bu = lf_bary[f, i, k]
        bv = lf_bary[f, (i + 1) % 3, k]
        ba = lf_bary[f, (i + 2) % 3, k]
        bb = lf_bary[g, (jg + 2) % 3, k]
        lf_bary[f, 0, k] = bu
        lf_bary[f, 1, k] = bb
        lf_bary[f, 2, k] = ba
        lf_bary[g, 0, k] = bb
        lf_bary[g, 1, k] = bv
        lf_bary[g, 2, k] = ba
    lf_v[f, 0] = u
    lf_v[f, 1] = b
    lf_v[f, 2] = a
    lf_v[g, 0] = b
    lf_v[g, 1] = v
    lf_v[g, 2] = a


@njit(cache=True, nogil=True)
def _improve_angles(lv_pos, lf_v, lf_alive, lf_root, lf_bary, lf_changed, cnt, cut, ncut, passes):
    """Flip the shared edge of two changed faces cut from the same input face (so the flip keeps the surface
    exactly) when the quad is convex and the flip raises the smaller of their smallest angles."""
    nlf = cnt[1]
    nb, nnb = _cut_neighbours(cut, ncut, cnt[0])
    # changed faces chained per root, so a face's partner across an edge is looked for among a few faces
    nroot = 0
    for f in range(nlf):
        if lf_root[f] + 1 > nroot:
            nroot = lf_root[f] + 1
    head = np.full(nroot, -1, np.int64)
    nxt = np.full(nlf, -1, np.int64)
    for f in range(nlf):
        if lf_alive[f] and lf_changed[f]:
            nxt[f] = head[lf_root[f]]
            head[lf_root[f]] = f
    for _ in range(passes):
        flipped = 0
        for f in range(nlf):
            if not lf_alive[f] or not lf_changed[f]:
                continue
            for i in range(3):
                u = lf_v[f, i]
                v = lf_v[f, (i + 1) % 3]
                a = lf_v[f, (i + 2) % 3]
                g, jg = _partner(lf_v, lf_alive, head, nxt, lf_root[f], u, v)
                if g < 0:
                    continue
                if _is_cut_nb(nb, nnb, cut, ncut, u, v):
                    continue
                b = lf_v[g, (jg + 2) % 3]
                if a == b:
                    continue
                # the new edge must not exist yet; within one root's faces is where it could
                dup = False
                h = head[lf_root[f]]
                while h >= 0:
                    if _face_edge_slot(lf_v, h, a, b) >= 0:
                        dup = True
                        break
                    h = nxt[h]
                # (outside this root the edge cannot exist: a and b would both lie on the root's border,
                # and then the quad is not strictly convex, which the test below rejects)
                if dup:
                    continue
                if not _flip_improves(lv_pos[u], lv_pos[v], lv_pos[a], lv_pos[b]):
                    continue
                _flip(lf_v, lf_bary, f, i, g, jg)
                flipped += 1
                break
        if flipped == 0:
            break


# ----------------------------------------------------------------------------------------------------------
# Quality: Steiner points where no triangulation of the existing vertices avoids a face under 1 degree.
#
# A crossing just beyond the snap distance from a vertex or an edge, on a mesh whose edges are much longer than
# that distance, leaves a polygon (bounded by root edges and cut edges, which may not change) that has a short
# side or a vertex close to a long side: every triangulation of its vertices has an angle of about d / L. A
# vertex inside it, fanned to the polygon's sides, brings that to about sqrt(d / L). The polygon (the
# *cavity*) is grown from the sliver across uncut edges to faces of the same root, so the new vertex lies
# inside that root's triangle, on no cut edge and no root edge (no T-junction, and no face outside the
# touched ones changes); it is placed where the fan's smallest angle is largest.
#
# A face of one step is a root of the next, and a later cut through a root of 1-2 degrees leaves pieces too
# narrow for any point inside it to help. So a width-0 tear (whose next step continues through the faces this
# one made) also refits its faces under 3 degrees, where a fan raises the cavity's smallest angle by half.
# A destructive tear removes the faces along its path, so it refits slivers only: more Steiner points beside
# the gap would sit next to the planes the next step cuts along.

_SIN_1DEG = 0.01745240643728351  # sin(1 degree): a face whose smallest angle has a smaller sine is a sliver
_SIN_FLAT = 1e-6  # a face whose smallest angle has a smaller sine is as good as flat: no pass may make one
_SIN_OK = _SIN_1DEG * (1.0 + 1e-6)  # what a fan's faces must reach to count as no sliver
_SIN_GOOD = 0.05233595624294383  # sin(3 degrees): a cavity whose fan reaches this is not grown further
_SIN_FIX = 0.05233595624294383  # sin(3 degrees): a width-0 tear refits its faces thinner than this
_GAIN = 1.5  # how much a fan must raise the smallest sine of the faces it replaces
_CAV_FACES = 6  # most faces one cavity takes
_CAV_VERTS = _CAV_FACES + 2
_MAX_STEINER = 16  # most Steiner points one step inserts
_SEARCH_ITERS = 48
_SEARCH_GAIN = 1e-9  # the relative gain a step of the search must make
_DIR_X = np.array([1.0, 0.7071067811865476, 0.0, -0.7071067811865476, -1.0, -0.7071067811865476, 0.0,
                   0.7071067811865476])
_DIR_Y = np.array([0.0, 0.7071067811865476, 1.0, 0.7071067811865476, 0.0, -0.7071067811865476, -1.0,
                   -0.7071067811865476])


@njit(cache=True, nogil=True)
def _sin_min_angle(pa, pb, pc):
    """Sine of the smallest angle of triangle abc (0 for a degenerate one). The smallest angle lies opposite
    the shortest edge, between the two longer ones, so its sine is twice the area over their product."""
    ux = pb[0] - pa[0]
    uy = pb[1] - pa[1]
    uz = pb[2] - pa[2]
    vx = pc[0] - pa[0]
    vy = pc[1] - pa[1]
    vz = pc[2] - pa[2]
    wx = pc[0] - pb[0]
    wy = pc[1] - pb[1]
    wz = pc[2] - pb[2]
    lu = np.sqrt(ux * ux + uy * uy + uz * uz)
    lv = np.sqrt(vx * vx + vy * vy + vz * vz)
    lw = np.sqrt(wx * wx + wy * wy + wz * wz)
    lmin = min(lu, min(lv, lw))
    if lmin <= 0.0:
        return 0.0
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    return np.sqrt(cx * cx + cy * cy + cz * cz) * lmin / (lu * lv * lw)


@njit(cache=True, nogil=True)
def _fan_quality(px, py, le, k, sx, sy, floor):
    """Smallest sine of the smallest angle over the fan (P_i, P_i+1, S) of polygon P (2-D, counter-clockwise,
    side lengths le); -1 if a face is not counter-clockwise. Where it is at or under ``floor``, a value at or
    under it, returned as soon as one face shows it: the search keeps only a point better than the best so
    far, and most tries are not."""
    worst = 1.0
    for i in range(k):
        j = i + 1 if i + 1 < k else 0
        ax = px[i] - sx
        ay = py[i] - sy
        bx = px[j] - sx
        by = py[j] - sy
        cr = ax * by - ay * bx
        if cr <= 0.0:
            return -1.0
        la = np.sqrt(ax * ax + ay * ay)
        lb = np.sqrt(bx * bx + by * by)
        lc = le[i]
        q = cr * min(la, min(lb, lc)) / (la * lb * lc)
        if q <= floor:
            return q
        if q < worst:
            worst = q
    return worst


@njit(cache=True, nogil=True)
def _fan_bound(px, py, k):
    """An upper bound of :func:`_fan_quality` from any point of polygon P (2-D, counter-clockwise): the two fan
    faces at a corner split its angle, so one of them has at most half of it there; the sine of half the
    sharpest corner (of 60 degrees at most: no triangle's smallest angle is larger)."""
    sharpest = np.pi
    for m in range(k):
        p = m - 1 if m > 0 else k - 1
        n = m + 1 if m + 1 < k else 0
        ax = px[p] - px[m]
        ay = py[p] - py[m]
        bx = px[n] - px[m]
        by = py[n] - py[m]
        angle = np.arctan2(bx * ay - by * ax, bx * ax + by * ay)  # from the next side round to the previous
        if angle < 0.0:
            angle += 2.0 * np.pi  # a reflex corner
        sharpest = min(sharpest, angle)
    return np.sin(min(0.5 * sharpest, np.pi / 3.0))


@njit(cache=True, nogil=True)
def _place_steiner(px, py, le, k, ax, ay, bx, by):
    """The point S of polygon P's kernel where the fan's smallest angle is largest: start at the middle of the
    kernel (the polygon's bounding box clipped by each side's inner half-plane) and climb by compass search
    (each face's smallest angle has convex superlevel sets in S, so their minimum has no false peak).
    Returns (quality as in _fan_quality, S); quality -1 when the kernel is empty."""
    xmin = px[0]
    xmax = px[0]
    ymin = py[0]
    ymax = py[0]
    for i in range(1, k):
        xmin = min(xmin, px[i])
        xmax = max(xmax, px[i])
        ymin = min(ymin, py[i])
        ymax = max(ymax, py[i])
    ax[0] = xmin
    ay[0] = ymin
    ax[1] = xmax
    ay[1] = ymin
    ax[2] = xmax
    ay[2] = ymax
    ax[3] = xmin
    ay[3] = ymax
    n = 4
    for i in range(k):
        j = i + 1 if i + 1 < k else 0
        ex = px[j] - px[i]
        ey = py[j] - py[i]
        m = 0
        for a in range(n):
            b = a + 1 if a + 1 < n else 0
            da = ex * (ay[a] - py[i]) - ey * (ax[a] - px[i])
            db = ex * (ay[b] - py[i]) - ey * (ax[b] - px[i])
            if da >= 0.0:
                bx[m] = ax[a]
                by[m] = ay[a]
                m += 1
            if (da >= 0.0) != (db >= 0.0):
                t = da / (da - db)
                bx[m] = ax[a] + t * (ax[b] - ax[a])
                by[m] = ay[a] + t * (ay[b] - ay[a])
                m += 1
        n = m
        if n < 3:
            return -1.0, 0.0, 0.0
        for a in range(n):
            ax[a] = bx[a]
            ay[a] = by[a]
    # Start at the kernel's area centroid, not the mean of its corners: clipping repeats a corner that lies on
    # a clipping line in one rounding and not in another, which would move a mean (and the point found).
    xmin = ax[0]
    xmax = ax[0]
    ymin = ay[0]
    ymax = ay[0]
    area = 0.0
    cx = 0.0
    cy = 0.0
    for a in range(n):
        b = a + 1 if a + 1 < n else 0
        w = ax[a] * ay[b] - ax[b] * ay[a]
        area += w
        cx += (ax[a] + ax[b]) * w
        cy += (ay[a] + ay[b]) * w
        xmin = min(xmin, ax[a])
        xmax = max(xmax, ax[a])
        ymin = min(ymin, ay[a])
        ymax = max(ymax, ay[a])
    if area <= 1e-12 * (xmax - xmin) * (ymax - ymin):
        return -1.0, 0.0, 0.0  # the kernel is (nearly) a point or a segment: no room for a point
    sx = cx / (3.0 * area)
    sy = cy / (3.0 * area)
    best = _fan_quality(px, py, le, k, sx, sy, -2.0)
    h = 0.25 * max(xmax - xmin, ymax - ymin)
    hmin = 1e-3 * h
    last = 0
    for _ in range(_SEARCH_ITERS):
        moved = False
        for t in range(8):
            d = (last + t) & 7
            cx = sx + h * _DIR_X[d]
            cy = sy + h * _DIR_Y[d]
            # A move must gain more than rounding: the fan's quality is flat along some directions (a ray
            # from a corner whose angle is the smallest), where a comparison of equal values would go either
            # way on inputs that differ in the last bit (a transformed copy of the mesh), and so would the point.
            floor = best + _SEARCH_GAIN * abs(best)
            q = _fan_quality(px, py, le, k, cx, cy, floor)
            if q > floor:
                best = q
                sx = cx
                sy = cy
                last = d
                moved = True
                break
        if moved:
            h *= 1.5
        else:
            h *= 0.5
            if h < hmin:
                break
    return best, sx, sy


@njit(cache=True, nogil=True)
def _fix_sliver(f, rpos, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, head, nxt,
                nb, nnb, cut, ncut, poly, pbary, cav, bpoly, bbary, bcav, px, py, le, ax, ay, bx, by):
    """Grow cavities from thin face f, find the best Steiner point of each, and fan the best one around its
    point if no fan face is under 1 degree and the fan raises the smallest sine of the faces it replaces by
    _GAIN. Returns 1 if a point was inserted, 0 if not, or a negative status on a full buffer."""
    root = lf_root[f]
    # the root's plane: origin at its corner 0, axis e1 along its edge 01, e2 in the plane (faces counter-
    # clockwise about the root's normal are counter-clockwise in (e1, e2))
    o = rpos[0]
    e1 = rpos[1] - o
    l01 = np.sqrt(_dot(e1, e1))
    nrm = _normal(rpos[0], rpos[1], rpos[2])
    ln = np.sqrt(_dot(nrm, nrm))
    if l01 <= 0.0 or ln <= 0.0:
        return 0
    for c in range(3):
        e1[c] /= l01
        nrm[c] /= ln
    e2 = np.array([nrm[1] * e1[2] - nrm[2] * e1[1], nrm[2] * e1[0] - nrm[0] * e1[2],
                   nrm[0] * e1[1] - nrm[1] * e1[0]])
    k = 3
    for i in range(3):
        poly[i] = lf_v[f, i]
        for c in range(3):
            pbary[i, c] = lf_bary[f, i, c]
    cav[0] = f
    ncav = 1
    cmin = _sin_min_angle(lv_pos[lf_v[f, 0]], lv_pos[lf_v[f, 1]], lv_pos[lf_v[f, 2]])
    best_q = -1.0
    bk = 0
    bsx = 0.0
    bsy = 0.0
    # breadth first over the cavity's faces; the sliver's own sides are tried longest first
    order = np.empty(3, np.int64)
    qi = 0
    done = False
    while qi < ncav and not done:
        c0 = cav[qi]
        for j in range(3):
            order[j] = j
        if qi == 0:
            ls = np.empty(3)
            for j in range(3):
                ls[j] = _dist(lv_pos[lf_v[c0, j]], lv_pos[lf_v[c0, (j + 1) % 3]])
            for a in range(3):
                for b in range(2 - a):
                    if ls[order[b]] < ls[order[b + 1]]:
                        t = order[b]
                        order[b] = order[b + 1]
                        order[b + 1] = t
        for jj in range(3):
            if ncav >= _CAV_FACES:
                done = True
                break
            j = order[jj]
            u = lf_v[c0, j]
            v = lf_v[c0, (j + 1) % 3]
            # the side must still be on the polygon (not made interior by a face added since)
            i = -1
            for m in range(k):
                if poly[m] == u and poly[(m + 1) % k] == v:
                    i = m
                    break
            if i < 0 or _is_cut_nb(nb, nnb, cut, ncut, u, v):
                continue
            g, jg = _partner(lf_v, lf_alive, head, nxt, root, u, v)
            if g < 0:
                continue  # a root edge, or a face that is gone
            w = lf_v[g, (jg + 2) % 3]
            dup = False
            for m in range(k):
                if poly[m] == w:
                    dup = True
                    break
            if dup:
                continue  # the polygon would touch itself or enclose a vertex
            for m in range(k, i + 1, -1):
                poly[m] = poly[m - 1]
                for c in range(3):
                    pbary[m, c] = pbary[m - 1, c]
            poly[i + 1] = w
            for c in range(3):
                pbary[i + 1, c] = lf_bary[g, (jg + 2) % 3, c]
            k += 1
            cav[ncav] = g
            ncav += 1
            cmin = min(cmin, _sin_min_angle(lv_pos[lf_v[g, 0]], lv_pos[lf_v[g, 1]], lv_pos[lf_v[g, 2]]))
            for m in range(k):
                p = lv_pos[poly[m]]
                px[m] = (p[0] - o[0]) * e1[0] + (p[1] - o[1]) * e1[1] + (p[2] - o[2]) * e1[2]
                py[m] = (p[0] - o[0]) * e2[0] + (p[1] - o[1]) * e2[1] + (p[2] - o[2]) * e2[2]
            # no point can do better than half the polygon's sharpest corner: skip the search when that could
            # not be kept (most of a sliver's first cavities, whose sharp corner is the sliver's own)
            need = max(_SIN_OK, _GAIN * cmin)
            if best_q >= 0.0:
                need = max(need, best_q + _SEARCH_GAIN * abs(best_q))
            if _fan_bound(px, py, k) * (1.0 + 1e-9) < need:
                continue
            for m in range(k):
                m1 = m + 1 if m + 1 < k else 0
                le[m] = np.sqrt((px[m1] - px[m]) ** 2 + (py[m1] - py[m]) ** 2)
            q, sx, sy = _place_steiner(px, py, le, k, ax, ay, bx, by)
            if q <= 0.0:
                continue
            if q < _SIN_OK or q < _GAIN * cmin:
                continue
            if q > best_q + _SEARCH_GAIN * abs(best_q):  # a larger cavity often ties: keep the smaller
                best_q = q
                bk = k
                bsx = sx
                bsy = sy
                for m in range(k):
                    bpoly[m] = poly[m]
                    for c in range(3):
                        bbary[m, c] = pbary[m, c]
                for m in range(ncav):
                    bcav[m] = cav[m]
            if q >= _SIN_GOOD:
                done = True
                break
        qi += 1
    if best_q < 0.0:
        return 0
    # the point, by its barycentric coordinates in the root (so it lies in the root's triangle exactly)
    x2 = _dot(rpos[2] - o, e1)
    y2 = _dot(rpos[2] - o, e2)
    b2 = bsy / y2
    b1 = (bsx - b2 * x2) / l01
    b0 = 1.0 - b1 - b2
    x = np.empty(3)
    for c in range(3):
        x[c] = b0 * rpos[0, c] + b1 * rpos[1, c] + b2 * rpos[2, c]
    xv = _new_vertex(lv_pos, lv_glob, cnt, x)
    if xv < 0:
        return FULL_VERTICES
    nc = bk - 2
    for i in range(bk):
        j = i + 1 if i + 1 < bk else 0
        if i < nc:
            g = bcav[i]
        else:
            g = _new_face(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, bcav[0], 0, 0, 0)
            if g < 0:
                return FULL_FACES
            nxt[g] = head[root]
            head[root] = g
        lf_v[g, 0] = bpoly[i]
        lf_v[g, 1] = bpoly[j]
        lf_v[g, 2] = xv
        for c in range(3):
            lf_bary[g, 0, c] = bbary[i, c]
            lf_bary[g, 1, c] = bbary[j, c]
        lf_bary[g, 2, 0] = b0
        lf_bary[g, 2, 1] = b1
        lf_bary[g, 2, 2] = b2
        lf_changed[g] = True
    return 1


@njit(cache=True, nogil=True)
def _fix_slivers(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
                 lf_changed, cnt, cut, ncut, sin_fix):
    """Insert Steiner points (see above) for the changed faces whose smallest angle has a sine under
    ``sin_fix`` and whose root is no sliver. Costs one pass over the faces when there is no such face. Returns
    0, or a negative status on a full buffer."""
    nlf = cnt[1]
    nsl = 0
    for f in range(nlf):
        if lf_alive[f] and lf_changed[f]:
            if _sin_min_angle(lv_pos[lf_v[f, 0]], lv_pos[lf_v[f, 1]], lv_pos[lf_v[f, 2]]) < sin_fix:
                nsl += 1
    if nsl == 0:
        return 0
    nb, nnb = _cut_neighbours(cut, ncut, cnt[0])
    # alive changed faces chained per root; new faces are pushed on as they are made
    nroot = cand.shape[0]
    head = np.full(nroot, -1, np.int64)
    nxt = np.full(lf_v.shape[0], -1, np.int64)
    for f in range(nlf):
        if lf_alive[f] and lf_changed[f]:
            nxt[f] = head[lf_root[f]]
            head[lf_root[f]] = f
    rpos = np.empty((3, 3))
    poly = np.empty(_CAV_VERTS, np.int64)
    pbary = np.empty((_CAV_VERTS, 3))
    cav = np.empty(_CAV_FACES, np.int64)
    bpoly = np.empty(_CAV_VERTS, np.int64)
    bbary = np.empty((_CAV_VERTS, 3))
    bcav = np.empty(_CAV_FACES, np.int64)
    px = np.empty(_CAV_VERTS)
    py = np.empty(_CAV_VERTS)
    le = np.empty(_CAV_VERTS)
    ax = np.empty(_CAV_VERTS + 5)
    ay = np.empty(_CAV_VERTS + 5)
    bx = np.empty(_CAV_VERTS + 5)
    by = np.empty(_CAV_VERTS + 5)
    inserted = 0
    for _ in range(2):
        nlf = cnt[1]
        before = inserted
        for f in range(nlf):
            if not lf_alive[f] or not lf_changed[f]:
                continue
            if _sin_min_angle(lv_pos[lf_v[f, 0]], lv_pos[lf_v[f, 1]], lv_pos[lf_v[f, 2]]) >= sin_fix:
                continue
            rf = cand[lf_root[f]]
            for i in range(3):
                for c in range(3):
                    rpos[i, c] = vertex_pos[face_vert[rf, i], c]
            if _sin_min_angle(rpos[0], rpos[1], rpos[2]) < _SIN_1DEG:
                continue  # the input face is a sliver itself
            if inserted >= _MAX_STEINER:
                return 0
            r = _fix_sliver(f, rpos, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                            head, nxt, nb, nnb, cut, ncut, poly, pbary, cav, bpoly, bbary, bcav, px, py, le,
                            ax, ay, bx, by)
            if r < 0:
                return r
            inserted += r
        if inserted == before:
            break
    return 0


# ----------------------------------------------------------------------------------------------------------
# Quality: a thin face no Steiner point inside its root mends, split on its long edge.
#
# A cut that ends or crosses a few snap caps from the long edge of a thin face that an earlier step made (whose
# corners this step may not move) leaves a *cap*: a face whose widest corner lies close to its long opposite
# edge, its smallest angle at a corner of that thin root, which a fan from any point inside the root splits
# further. Its long edge is split instead, both faces on it (whatever their roots: a point on an edge has valid
# barycentric coordinates in either face, and there is no T-junction; the edge must not be cut and both faces
# must be in the local mesh), and the edges opposite the new vertex are flipped where that widens the smallest
# angle, as _improve_angles does: the new vertex gives the thin corner's face a better diagonal. A split keeps
# the face's angles at the ends of the edge, so one under 1 degree there must have an edge that may flip (one
# of 1-3 degrees may stay). The point is tried at the foot of the widest corner and at 1, 4 and 16 times that
# corner's height (at least the snap distance) on either side of it; the best is kept if it leaves fewer faces
# under 1 degree, or as many and fewer under the refit threshold (3 degrees at width 0, see above), and none is
# kept otherwise. At width 0 a point within twice the plane snap of one of the step's planes is not tried: the
# next step, going on along about the same plane, would take it as lying on its plane and run the cut through
# it, off the line by up to the snap. A cap along the cut has all those points that near, so the points of its
# edge at just that distance are tried too. Where none of those helps, the points between once and twice the
# plane snap are tried (and those of the edge at just once the snap): a step along the same plane does not snap
# them, and only a stroke that turns could. A cut that runs at a degree or two beside a long edge and ends
# inside the face, under a snap cap from the edge, needs one of them: the cap's smallest angle opposite its
# tip stays under 1 degree unless the edge is split within a few tens of snap caps of the tip, where the edge is
# still nearer the plane than twice the snap. Faces under 1 degree get the few tries first.

_MAX_CAPS = 4  # most faces one step tries to mend so
_THIN_WEIGHT = 1 << 20  # a face under 1 degree outweighs any number of faces under sin_fix
_CAP_OFFSETS = np.array([0.0, -1.0, 1.0, -4.0, 4.0, -16.0, 16.0])


@njit(cache=True, nogil=True)
def _append_new(out, n, t):
    """Append t to ``out[:n]`` unless it is there already; returns the new count."""
    for m in range(n):
        if out[m] == t:
            return n
    out[n] = t
    return n + 1


@njit(cache=True, nogil=True)
def _cap_params(pa, pu, pv, sd, out):
    """Where on segment uv (parameters from u) to try the point for the cap with widest corner a: the foot of
    a's perpendicular, then at 1, 4 and 16 times a's height (at least sd) on either side of it, each kept at
    least sd from either end. Returns how many were written to ``out`` (0 if uv is shorter than 2 sd)."""
    ex = pv[0] - pu[0]
    ey = pv[1] - pu[1]
    ez = pv[2] - pu[2]
    ll = ex * ex + ey * ey + ez * ez
    elen = np.sqrt(ll)
    if elen <= 0.0 or elen < 2.0 * sd:
        return 0
    wx = pa[0] - pu[0]
    wy = pa[1] - pu[1]
    wz = pa[2] - pu[2]
    foot = (wx * ex + wy * ey + wz * ez) / elen
    hx = wx - foot * ex / elen
    hy = wy - foot * ey / elen
    hz = wz - foot * ez / elen
    step = max(np.sqrt(hx * hx + hy * hy + hz * hz), sd)
    n = 0
    for k in range(_CAP_OFFSETS.shape[0]):
        d = foot + _CAP_OFFSETS[k] * step
        if d < sd:
            d = sd
        elif d > elen - sd:
            d = elen - sd
        t = d / elen
        n = _append_new(out, n, t)
    return n


@njit(cache=True, nogil=True)
def _cap_far_params(pu, pv, planes, gap, sd, out, n):
    """Append to ``out[:n]`` the parameters (from u) where segment uv is ``gap`` (times 1 + 1e-6) from one of
    the planes on either side, kept if at least sd from either end and new: the points nearest the cap's foot
    that the plane gap of _fix_caps allows, when the cap lies along a cut and every point of _cap_params is
    nearer. Returns the new count."""
    elen = _dist(pu, pv)
    if elen <= 0.0:
        return n
    lo = sd / elen
    hi = 1.0 - lo
    g = gap * (1.0 + 1e-6)
    for pl in range(planes.shape[0]):
        su = planes[pl, 0] * pu[0] + planes[pl, 1] * pu[1] + planes[pl, 2] * pu[2] - planes[pl, 3]
        sv = planes[pl, 0] * pv[0] + planes[pl, 1] * pv[1] + planes[pl, 2] * pv[2] - planes[pl, 3]
        if su == sv:
            continue
        for side in range(2):
            t = ((g if side == 0 else -g) - su) / (sv - su)
            if t < lo or t > hi:
                continue
            n = _append_new(out, n, t)
    return n


@njit(cache=True, nogil=True)
def _thin_score(pa, pb, pc, sin_fix):
    """_THIN_WEIGHT for a face under 1 degree, plus 1 for one under ``sin_fix``."""
    return _thin_weight(_sin_min_angle(pa, pb, pc), sin_fix)


@njit(cache=True, nogil=True)
def _thin_weight(q, sin_fix):
    """_thin_score of a face whose smallest angle has sine q."""
    n = 0
    if q < _SIN_1DEG:
        n += _THIN_WEIGHT
    if q < sin_fix:
        n += 1
    return n


@njit(cache=True, nogil=True)
def _edge_partner(lf_v, lf_alive, nlf, u, v):
    """The alive local face with directed edge v -> u and the corner that edge starts at; (-1, -1) if none."""
    for h in range(nlf):
        if lf_alive[h]:
            j = _edge_corner(lf_v, h, u, v)
            if j >= 0:
                return h, j
    return -1, -1


@njit(cache=True, nogil=True)
def _flippable(lf_v, lf_alive, lf_root, lf_changed, nlf, cut, ncut, f, u, v):
    """Whether face f's edge u -> v may be flipped at all: uncut, with a changed face of f's root across it."""
    if _is_cut(cut, ncut, u, v):
        return False
    g, _ = _edge_partner(lf_v, lf_alive, nlf, u, v)
    return g >= 0 and lf_changed[g] and lf_root[g] == lf_root[f]


@njit(cache=True, nogil=True)
def _save_face(lf_v, lf_bary, lf_changed, f, sv, sv_bary, n):
    """Keep face f (id, corners, changed flag) in row n of ``sv`` and its barycentric coordinates in
    ``sv_bary``, for _fix_caps_under's undo. Returns n + 1."""
    sv[n, 0] = f
    for i in range(3):
        sv[n, 1 + i] = lf_v[f, i]
        for k in range(3):
            sv_bary[n, i, k] = lf_bary[f, i, k]
    sv[n, 4] = lf_changed[f]
    return n + 1


@njit(cache=True, nogil=True)
def _undo(lf_v, lf_alive, lf_bary, lf_changed, cnt, sv, sv_bary, nsv, n0, n1):
    """Put back the faces saved in rows ``[:nsv]`` of ``sv`` and ``sv_bary`` (see _save_face) and drop every
    vertex and face made since the local mesh had n0 vertices and n1 faces."""
    for r in range(nsv):
        h = sv[r, 0]
        for i in range(3):
            lf_v[h, i] = sv[r, 1 + i]
            for c in range(3):
                lf_bary[h, i, c] = sv_bary[r, i, c]
        lf_changed[h] = sv[r, 4] != 0
    for h in range(n1, cnt[1]):
        lf_alive[h] = False
    cnt[0] = n0
    cnt[1] = n1


@njit(cache=True, nogil=True)
def _cap_flip_partner(lf_v, lf_alive, lf_root, lf_changed, nlf, cut, ncut, h, xv, inc, m):
    """For _try_cap: the face across face h's edge opposite xv and the corner that edge starts at, where the
    edge may be flipped (uncut, a changed face of h's root across it, and the flip makes a new edge at xv,
    whose faces are ``inc[:m]``); (-1, -1) where it may not. It depends on the faces' corners only."""
    _, p, q = _opposite(lf_v, h, xv)
    if _is_cut(cut, ncut, p, q):
        return -1, -1
    g, jg = _edge_partner(lf_v, lf_alive, nlf, p, q)
    if g < 0 or not lf_changed[g] or lf_root[g] != lf_root[h]:
        return -1, -1
    b = lf_v[g, (jg + 2) % 3]
    if b == xv or _has_edge_among(lf_v, inc, m, xv, b):
        return -1, -1
    return g, jg


@njit(cache=True, nogil=True)
def _score_faces(lv_pos, lf_v, fs, n, sin_fix, n0):
    """The _thin_score total and the smallest sine of the smallest angle over faces ``fs[:n]`` that have a
    vertex made since the local mesh had ``n0`` vertices (all of them for n0 = 0), for a try's undo test."""
    total = 0
    worst = 1.0
    for j in range(n):
        g = fs[j]
        if lf_v[g, 0] >= n0 or lf_v[g, 1] >= n0 or lf_v[g, 2] >= n0:
            q = _sin_min_angle(_pt(lv_pos, lf_v[g, 0]), _pt(lv_pos, lf_v[g, 1]), _pt(lv_pos, lf_v[g, 2]))
            total += _thin_weight(q, sin_fix)
            worst = min(worst, q)
    return total, worst


@njit(cache=True, nogil=True)
def _try_cap(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut, u, v, t,
             sin_fix, fs, nfs, before, pre, inc, sv, sv_bary):
    """Split edge uv at t, then flip the edges opposite the new vertex where that raises the smallest angle (as
    _improve_angles does; every face this changes or makes has the new vertex as a corner). Returns (score of
    the faces made minus that of the faces they replace, as _thin_score sums it; smallest sine of the faces at
    the new vertex; whether none of them is thin; how many faces were saved), or (0, status, False, saved)
    with a status < 0 on a full buffer.

    ``fs[:nfs]`` are the faces on uv in increasing order and ``before`` their score; the caller has saved them
    in rows ``[:nfs]`` of ``sv`` and ``sv_bary`` (see _save_face), and each face a flip changes is saved after
    them. ``pre`` holds what _cap_flip_partner found for each of the split's faces before any flip, -2 where not
    yet known: it is the same for every t, the mesh being the same before each try. ``inc`` is scratch."""
    nlf = cnt[1]
    nsv = nfs
    xv = _split_edge_of(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, fs, nfs, u, v,
                        t)
    if xv == -1:
        return 0, float(FULL_FACES), False, nsv
    if xv == -2:
        return 0, float(FULL_VERTICES), False, nsv
    # The faces at the new vertex, in order (no other face has it): the split keeps the faces on the edge and
    # makes new ones after them, and a flip turns one more face towards it. Looking among them alone (not all
    # local faces) visits them in the order a scan of the local mesh would.
    m = 0
    for j in range(nfs):
        inc[m] = fs[j]
        m += 1
    for h in range(nlf, cnt[1]):
        inc[m] = h
        m += 1
    nlf = cnt[1]
    fresh = True  # no flip yet: the faces are those of any try's split
    for _ in range(8):
        flipped = False
        j = 0
        while j < m:
            h = inc[j]
            j += 1
            if fresh and pre[j - 1, 0] != -2:
                g = pre[j - 1, 0]
                jg = pre[j - 1, 1]
            else:
                g, jg = _cap_flip_partner(lf_v, lf_alive, lf_root, lf_changed, nlf, cut, ncut, h, xv, inc, m)
                if fresh:
                    pre[j - 1, 0] = g
                    pre[j - 1, 1] = jg
            if g < 0:
                continue
            ix, p, q = _opposite(lf_v, h, xv)
            b = lf_v[g, (jg + 2) % 3]
            if not _flip_improves(_pt(lv_pos, p), _pt(lv_pos, q), _pt(lv_pos, xv), _pt(lv_pos, b)):
                continue
            before += _thin_score(_pt(lv_pos, q), _pt(lv_pos, p), _pt(lv_pos, b), sin_fix)
            # g joins the faces at the new vertex, in order: after h, a scan would still reach it this round
            k = m
            while k > 0 and inc[k - 1] >= g:
                k -= 1
            if k == m or inc[k] != g:  # (only a degenerate face could be there already)
                nsv = _save_face(lf_v, lf_bary, lf_changed, g, sv, sv_bary, nsv)
                for r in range(m, k, -1):
                    inc[r] = inc[r - 1]
                inc[k] = g
                m += 1
                if k < j:
                    j += 1
            _flip(lf_v, lf_bary, h, (ix + 1) % 3, g, jg)
            flipped = True
            fresh = False
        if not flipped:
            break
    after, worst = _score_faces(lv_pos, lf_v, inc, m, sin_fix, 0)
    return after - before, worst, after == 0, nsv


@njit(cache=True, nogil=True)
def _has_edge_among(lf_v, fs, n, a, b):
    """Whether one of the faces ``fs[:n]`` has edge {a, b}."""
    for j in range(n):
        if _face_edge_slot(lf_v, fs[j], a, b) >= 0:
            return True
    return False


@njit(cache=True, nogil=True)
def _widest_corner(lv_pos, lf_v, f):
    """The corner of face f with the widest angle (the smallest cosine; a corner with a zero-length side is
    skipped)."""
    ia = 0
    cmin = 2.0
    for i in range(3):
        o = _pt(lv_pos, lf_v[f, i])
        p = _pt(lv_pos, lf_v[f, (i + 1) % 3])
        q = _pt(lv_pos, lf_v[f, (i + 2) % 3])
        nu = _dist(p, o)
        nv = _dist(q, o)
        if nu <= 0.0 or nv <= 0.0:
            continue
        cs = ((p[0] - o[0]) * (q[0] - o[0]) + (p[1] - o[1]) * (q[1] - o[1]) + (p[2] - o[2]) * (q[2] - o[2])) \
            / (nu * nv)
        if cs < cmin:
            cmin = cs
            ia = i
    return ia


@njit(cache=True, nogil=True)
def _end_angle_weight(lv_pos, o, p, q, sin_fix):
    """_thin_weight of the angle at o between o -> p and o -> q when it is acute (a face with that angle has no
    larger smallest angle, so no smaller weight); 0 when it is not."""
    ux = lv_pos[p, 0] - lv_pos[o, 0]
    uy = lv_pos[p, 1] - lv_pos[o, 1]
    uz = lv_pos[p, 2] - lv_pos[o, 2]
    vx = lv_pos[q, 0] - lv_pos[o, 0]
    vy = lv_pos[q, 1] - lv_pos[o, 1]
    vz = lv_pos[q, 2] - lv_pos[o, 2]
    lu = np.sqrt(ux * ux + uy * uy + uz * uz)
    lv = np.sqrt(vx * vx + vy * vy + vz * vz)
    if lu <= 0.0 or lv <= 0.0 or ux * vx + uy * vy + uz * vz <= 0.0:
        return 0
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    return _thin_weight(np.sqrt(cx * cx + cy * cy + cz * cz) / (lu * lv), sin_fix)


@njit(cache=True, nogil=True)
def _cap_futile(lv_pos, lf_v, lf_alive, lf_root, lf_changed, nlf, cut, ncut, u, v, sin_fix):
    """Whether no split of edge uv, whatever flips follow it, can lower the _thin_score total, so that
    _fix_caps_under would keep no point on it wherever it tried one.

    Each face h on uv, with third corner c, leaves faces (c, u, x) and (c, x, v) at the new point x, which keep
    h's angles at u and at v for as long as their edges c-u and c-v do not flip, and no flip makes a face of
    a smaller weight than the angle's. An edge that is cut, on the boundary, or has across it a face no flip
    may take (an unchanged one, or one of a root no face on uv has) never flips, and a flip does not change
    which faces an edge not at x has: that angle's weight stays in the total after the try. The total before
    grows only by the faces the flips replace, changed faces of the roots of the faces on uv that are not at
    x: when even all of them cannot outweigh the angles that stay, no try lowers the total."""
    hs = np.empty(2, np.int64)
    nfs = 0
    before = 0
    for h in range(nlf):
        if lf_alive[h] and _face_edge_slot(lf_v, h, u, v) >= 0:
            if nfs == 2:
                return False
            hs[nfs] = h
            nfs += 1
            before += _thin_score(_pt(lv_pos, lf_v[h, 0]), _pt(lv_pos, lf_v[h, 1]), _pt(lv_pos, lf_v[h, 2]),
                                  sin_fix)
    if nfs == 0:
        return False
    r0 = lf_root[hs[0]]
    r1 = lf_root[hs[nfs - 1]]
    stays = 0
    for j in range(nfs):
        h = hs[j]
        c = lf_v[h, 0] + lf_v[h, 1] + lf_v[h, 2] - u - v
        for e in range(2):
            end = u if e == 0 else v
            w = _end_angle_weight(lv_pos, end, c, v if e == 0 else u, sin_fix)
            if w == 0:
                continue
            fixed = _is_cut(cut, ncut, c, end)
            if not fixed:
                fixed = True  # on the boundary, unless a face across is found
                for g in range(nlf):
                    if g != h and lf_alive[g] and _face_edge_slot(lf_v, g, c, end) >= 0:
                        fixed = not lf_changed[g] or (lf_root[g] != r0 and lf_root[g] != r1)
                        break
            if fixed:
                stays += w
    if stays == 0 or stays < before:
        return False
    # the faces flips could replace
    for g in range(nlf):
        if lf_alive[g] and lf_changed[g] and (lf_root[g] == r0 or lf_root[g] == r1) and g != hs[0] \
                and g != hs[nfs - 1]:
            before += _thin_score(_pt(lv_pos, lf_v[g, 0]), _pt(lv_pos, lf_v[g, 1]), _pt(lv_pos, lf_v[g, 2]),
                                  sin_fix)
            if before > stays:
                return False
    return stays >= before


@njit(cache=True, nogil=True)
def _plane_dist_min(lv_pos, u, v, t, planes):
    """The distance of the point at t along edge uv from the nearest of ``planes`` (1e300 with none)."""
    dmin = 1e300
    for pl in range(planes.shape[0]):
        sp = -planes[pl, 3]
        for c in range(3):
            sp += planes[pl, c] * (lv_pos[u, c] + t * (lv_pos[v, c] - lv_pos[u, c]))
        dmin = min(dmin, abs(sp))
    return dmin


@njit(cache=True, nogil=True)
def _fix_caps_under(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut,
                    snap_base, snap_rel, snap_cap, sin_fix, planes, plane_gap, plane_snap, ts, lim_lo, lim,
                    tries):
    """One pass of _fix_caps over the changed faces whose smallest angle has a sine in [``lim_lo``, ``lim``),
    with ``tries`` of _MAX_CAPS used. Returns how many are used then, or a negative status on a full buffer."""
    f = 0
    while f < cnt[1] and tries < _MAX_CAPS:
        if not lf_alive[f] or not lf_changed[f]:
            f += 1
            continue
        qf = _sin_min_angle(_pt(lv_pos, lf_v[f, 0]), _pt(lv_pos, lf_v[f, 1]), _pt(lv_pos, lf_v[f, 2]))
        if qf >= lim or qf < lim_lo:
            f += 1
            continue
        # the widest corner a and its opposite edge u -> v
        ia = _widest_corner(lv_pos, lf_v, f)
        a = lf_v[f, ia]
        u = lf_v[f, (ia + 1) % 3]
        v = lf_v[f, (ia + 2) % 3]
        ff = f
        f += 1
        n1 = cnt[1]
        if _is_cut(cut, ncut, u, v):
            continue
        # both faces of the edge must be in the local mesh (else the split would leave a T-junction)
        g, _ = _edge_partner(lf_v, lf_alive, n1, u, v)
        if g < 0:
            continue
        # the split keeps the face's angles at u and v: one under 1 degree must have a flip that can widen it
        # (one between 1 degree and sin_fix may stay: the split still mends the face's sliver at the other end)
        elen = _dist(lv_pos[u], lv_pos[v])
        la = _dist(lv_pos[a], lv_pos[u])
        lb = _dist(lv_pos[a], lv_pos[v])
        nrm = _normal(lv_pos[a], lv_pos[u], lv_pos[v])
        twice = np.sqrt(_dot(nrm, nrm))
        if twice < _SIN_1DEG * elen * la and not _flippable(lf_v, lf_alive, lf_root, lf_changed, n1, cut, ncut, ff,
                                                          a, u):
            continue  # the angle at u: twice the area over its two sides
        if twice < _SIN_1DEG * elen * lb and not _flippable(lf_v, lf_alive, lf_root, lf_changed, n1, cut, ncut, ff,
                                                          v, a):
            continue
        sd = _snap_dist(elen, snap_base, snap_rel, snap_cap)
        nt = _cap_params(lv_pos[a], lv_pos[u], lv_pos[v], sd, ts)
        if nt == 0:
            continue
        if plane_gap > 0.0:
            nt = _cap_far_params(lv_pos[u], lv_pos[v], planes, plane_gap, sd, ts, nt)
            if plane_snap < plane_gap:
                nt = _cap_far_params(lv_pos[u], lv_pos[v], planes, plane_snap, sd, ts, nt)
        tries += 1
        # skipped (but counted as a try all the same, so the faces tried are those they were without these
        # tests): a face with no point far enough from the planes for either tier below, and one no point helps
        far = False
        for k in range(nt):
            dmin = _plane_dist_min(lv_pos, u, v, ts[k], planes)
            if dmin >= plane_gap or (plane_snap < plane_gap and dmin >= plane_snap):
                far = True
                break
        if not far or _cap_futile(lv_pos, lf_v, lf_alive, lf_root, lf_changed, n1, cut, ncut, u, v, sin_fix):
            continue
        n0 = cnt[0]
        # scratch for _try_cap, in one allocation: the faces on uv, those at the new vertex, what it found
        # before any flip, and the faces it saves (few: a try changes only faces at the new vertex, and the undo
        # puts back just those). A try's faces are among the n1 + (faces on uv) <= 2 n1 after its split (the
        # local mesh's buffers are sized for the whole step, far more).
        ws = np.empty((2 * n1, 9), np.int64)
        fs = ws[:, 0]
        inc = ws[:, 1]
        pre = ws[:, 2:4]
        sv = ws[:, 4:9]
        sv_bary = np.empty((2 * n1, 3, 3))
        # each try starts from this mesh: the faces on uv, their score and their saved state are the same for all
        nfs = 0
        before = 0
        for h in range(n1):
            if lf_alive[h] and _face_edge_slot(lf_v, h, u, v) >= 0:
                fs[nfs] = h
                before += _thin_score(_pt(lv_pos, lf_v[h, 0]), _pt(lv_pos, lf_v[h, 1]), _pt(lv_pos, lf_v[h, 2]),
                                      sin_fix)
                nfs = _save_face(lf_v, lf_bary, lf_changed, h, sv, sv_bary, nfs)
        for j in range(2 * nfs):
            pre[j, 0] = -2
        best_d = 0
        best_q = -1.0
        best_k = -1
        kept = False
        # points at least plane_gap from every plane first; only if none helps, those nearer than that but
        # beyond plane_snap
        for tier in range(2):
            if tier == 1 and (kept or best_k >= 0 or plane_snap >= plane_gap):
                break
            for k in range(nt):
                dmin = _plane_dist_min(lv_pos, u, v, ts[k], planes)
                if (dmin < plane_gap) if tier == 0 else (dmin < plane_snap or dmin >= plane_gap):
                    continue
                dk, qk, clean, nsv = _try_cap(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
                                              lf_changed, cnt, cut, ncut, u, v, ts[k], sin_fix, fs, nfs, before,
                                              pre, inc, sv, sv_bary)
                if qk < 0.0:
                    return int(qk)
                if dk < 0 and (clean or lim_lo > 0.0):
                    # no thin face at the new vertex: nothing later can do better; and between 1 degree and
                    # sin_fix, the first point that mends the face will do (the tries there are many)
                    kept = True
                    break
                if dk < best_d or (dk == best_d and best_k >= 0 and qk > best_q):
                    best_d = dk
                    best_q = qk
                    best_k = k
                _undo(lf_v, lf_alive, lf_bary, lf_changed, cnt, sv, sv_bary, nsv, n0, n1)
        if best_k >= 0 and not kept:
            _try_cap(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut, u, v,
                     ts[best_k], sin_fix, fs, nfs, before, pre, inc, sv, sv_bary)
    return tries


@njit(cache=True, nogil=True)
def _fix_caps(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut,
              snap_base, snap_rel, snap_cap, sin_fix, planes, plane_gap, plane_snap):
    """Split the long edge of changed faces whose smallest angle has a sine under ``sin_fix`` (see above) where
    that leaves fewer faces under 1 degree, or else under ``sin_fix``. Costs one pass over the faces when there
    is no such face. A point closer than ``plane_gap`` to one of the step's (unbounded) planes is tried only
    where no farther point helps, and one closer than ``plane_snap`` never: the next step, which goes on about
    along them, would snap its cut to it. Returns 0, or a negative status on a full buffer."""
    ts = np.empty(_CAP_OFFSETS.shape[0] + 4 * planes.shape[0])
    # faces under 1 degree first, then those under sin_fix: the tries are few
    r = _fix_caps_under(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut,
                        snap_base, snap_rel, snap_cap, sin_fix, planes, plane_gap, plane_snap, ts, 0.0, _SIN_1DEG,
                        0)
    if r < 0 or sin_fix <= _SIN_1DEG:
        return min(r, 0)
    r = _fix_caps_under(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut,
                        snap_base, snap_rel, snap_cap, sin_fix, planes, plane_gap, plane_snap, ts, _SIN_1DEG,
                        sin_fix, r)
    return min(r, 0)


# ----------------------------------------------------------------------------------------------------------
# Apexes: a new vertex just beyond a snap from a face's long edge.
#
# A point the step makes (the end of a chord inside a face, say) can land a little beyond the snap distance
# from a long edge of the face it ends up in, which leaves a cap under 1 degree at that edge's ends: no split
# of the edge mends it (each half keeps an angle under 1 degree at its far end, and the faces across are too
# far for a flip to help), nor any point inside. Moving the new point onto the edge does, within the snap
# cap, where all its faces are cut from one input face: the cap then has no area and goes, and the face across
# the edge is split at the point. In the cap's root the point's coordinates are those of the edge's ends,
# interpolated; in another root of that input face (the point lay on an edge an earlier step made inside it)
# they are extrapolated, which is exact for attributes linear across the input face, and limited by bary_out
# for renormalised ones as where a point is dropped (below). The cap's root keeps the point inside, and the
# record writes it first there (:func:`_homes_first`).

_MAX_APEXES = 4  # most caps one step tries to mend so


@njit(cache=True, nogil=True)
def _cross_dot(pa, pb, pc, n):
    """(pb - pa) x (pc - pa) . n."""
    c = _cross(pa, pb, pc)
    return c[0] * n[0] + c[1] * n[1] + c[2] * n[2]


@njit(cache=True, nogil=True)
def _on_open_cut(lf_v, fs, n, cut, ncut, x):
    """Whether x, with faces ``fs[:n]``, lies on a cut edge that still has a face on both sides (a width-0 cut,
    before the split)."""
    for j in range(n):
        h = fs[j]
        for i in range(3):
            y = lf_v[h, i]
            if y != x and _is_cut(cut, ncut, x, y) and _faces_on_edge(lf_v, fs, n, x, y) >= 2:
                return True
    return False


@njit(cache=True, nogil=True)
def _fix_apexes(vertex_pos, face_vert, cand, face_origin, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
                lf_changed, cnt, cut, ncut, snap_cap, bary_out):
    """Move the new widest corner of changed faces under 1 degree onto the opposite edge (see above), where it
    is nearer than ``snap_cap`` and that leaves fewer faces under 1 degree, its coordinates in the roots of its
    other faces no farther than ``bary_out`` outside them. Returns 0, or a negative status on a full buffer."""
    tries = 0
    bo = np.empty(3)
    f = 0
    while f < cnt[1] and tries < _MAX_APEXES:
        ff = f
        f += 1
        if not lf_alive[ff] or not lf_changed[ff]:
            continue
        if _sin_min_angle(_pt(lv_pos, lf_v[ff, 0]), _pt(lv_pos, lf_v[ff, 1]), _pt(lv_pos, lf_v[ff, 2])) >= _SIN_1DEG:
            continue
        ix = _widest_corner(lv_pos, lf_v, ff)
        x = lf_v[ff, ix]
        u = lf_v[ff, (ix + 1) % 3]
        v = lf_v[ff, (ix + 2) % 3]
        if lv_glob[x] >= 0:
            continue  # an existing vertex never moves
        h, t = _point_segment_dist(lv_pos[x], lv_pos[u], lv_pos[v])
        elen = _dist(lv_pos[u], lv_pos[v])
        if h >= snap_cap or t * elen <= h or (1.0 - t) * elen <= h:
            continue  # too far, or nearer an end: the cap is a needle there
        nlf = cnt[1]
        # (allocated here, not per step: most steps have no such face)
        inc = np.empty(nlf, np.int64)
        nrm = np.empty((nlf, 3))
        m = 0
        same = True
        roots = 1  # 1 + how many faces at x have a root other than ff's (all of ff's input face)
        origin = face_origin[cand[lf_root[ff]]]
        for g in range(nlf):
            if lf_alive[g] and (lf_v[g, 0] == x or lf_v[g, 1] == x or lf_v[g, 2] == x):
                if lf_root[g] != lf_root[ff]:
                    if face_origin[cand[lf_root[g]]] != origin:
                        same = False
                        break
                    roots += 1
                inc[m] = g
                m += 1
        if not same or (roots > 1 and _on_open_cut(lf_v, inc, m, cut, ncut, x)):
            continue  # (the split along a cut would give each side a copy of x, maybe in other roots only)
        xb = np.empty((m, 3))  # x's coordinates in each face's root, after the move
        # across uv: a face to split at x, or none on a cut edge, which a destructive step's gap opened
        g, jg = _edge_partner(lf_v, lf_alive, nlf, u, v)
        if (g >= 0) == _is_cut(cut, ncut, u, v):
            continue
        w = lf_v[g, (jg + 2) % 3] if g >= 0 else -1
        if w == x:
            continue
        tries += 1
        before = 0
        for j in range(m):
            h2 = inc[j]
            before += _thin_score(_pt(lv_pos, lf_v[h2, 0]), _pt(lv_pos, lf_v[h2, 1]), _pt(lv_pos, lf_v[h2, 2]),
                                  _SIN_1DEG)
            nrm[j] = _normal(lv_pos[lf_v[h2, 0]], lv_pos[lf_v[h2, 1]], lv_pos[lf_v[h2, 2]])
        if g >= 0:
            before += _thin_score(_pt(lv_pos, lf_v[g, 0]), _pt(lv_pos, lf_v[g, 1]), _pt(lv_pos, lf_v[g, 2]),
                                  _SIN_1DEG)
            ng = _normal(lv_pos[lf_v[g, 0]], lv_pos[lf_v[g, 1]], lv_pos[lf_v[g, 2]])
        old0 = lv_pos[x, 0]
        old1 = lv_pos[x, 1]
        old2 = lv_pos[x, 2]
        for k in range(3):
            lv_pos[x, k] = lv_pos[u, k] + t * (lv_pos[v, k] - lv_pos[u, k])
        after = 0
        ok = True
        for j in range(m):
            h2 = inc[j]
            if h2 == ff:
                continue
            if _cross_dot(lv_pos[lf_v[h2, 0]], lv_pos[lf_v[h2, 1]], lv_pos[lf_v[h2, 2]], nrm[j]) <= 0.0 or \
                    _sin_min_angle(_pt(lv_pos, lf_v[h2, 0]), _pt(lv_pos, lf_v[h2, 1]),
                                   _pt(lv_pos, lf_v[h2, 2])) < _SIN_FLAT:
                ok = False  # the move would fold the face over, or flatten it (a corner also on uv)
                break
            after += _thin_score(_pt(lv_pos, lf_v[h2, 0]), _pt(lv_pos, lf_v[h2, 1]), _pt(lv_pos, lf_v[h2, 2]),
                                 _SIN_1DEG)
        if ok and g >= 0:
            # g = (v, u, w) from its corner jg becomes (v, x, w) and (x, u, w)
            if _cross_dot(lv_pos[v], lv_pos[x], lv_pos[w], ng) <= 0.0 or \
                    _cross_dot(lv_pos[x], lv_pos[u], lv_pos[w], ng) <= 0.0:
                ok = False
            else:
                after += _thin_score(_pt(lv_pos, v), _pt(lv_pos, x), _pt(lv_pos, w), _SIN_1DEG)
                after += _thin_score(_pt(lv_pos, x), _pt(lv_pos, u), _pt(lv_pos, w), _SIN_1DEG)
        if ok and roots > 1:
            for j in range(m):
                r = lf_root[inc[j]]
                if r == lf_root[ff]:
                    continue
                rt = cand[r]
                if not _barycentric(lv_pos[x], vertex_pos[face_vert[rt, 0]], vertex_pos[face_vert[rt, 1]],
                                    vertex_pos[face_vert[rt, 2]], bo):
                    ok = False
                    break
                if _beyond(bo) > bary_out:
                    ok = False
                    break
                for k in range(3):
                    xb[j, k] = bo[k]
        if not ok or after >= before:
            lv_pos[x, 0] = old0
            lv_pos[x, 1] = old1
            lv_pos[x, 2] = old2
            continue
        if g >= 0 and _split_at(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, g, jg, u, x, t) < 0:
            return FULL_FACES
        # x's coordinates in its root, at its new place on uv (of the cap, from the same root)
        iu = (ix + 1) % 3
        iv = (ix + 2) % 3
        bx0 = (1.0 - t) * lf_bary[ff, iu, 0] + t * lf_bary[ff, iv, 0]
        bx1 = (1.0 - t) * lf_bary[ff, iu, 1] + t * lf_bary[ff, iv, 1]
        bx2 = (1.0 - t) * lf_bary[ff, iu, 2] + t * lf_bary[ff, iv, 2]
        for j in range(m):
            h2 = inc[j]
            for i in range(3):
                if lf_v[h2, i] != x:
                    continue
                if lf_root[h2] == lf_root[ff]:
                    lf_bary[h2, i, 0] = bx0
                    lf_bary[h2, i, 1] = bx1
                    lf_bary[h2, i, 2] = bx2
                else:
                    for k in range(3):
                        lf_bary[h2, i, k] = xb[j, k]
        lf_alive[ff] = False
        lf_changed[ff] = True
    return 0


# ----------------------------------------------------------------------------------------------------------
# Needles: a face under 1 degree in a strip that widens away from its shortest edge.
#
# A face that an earlier step left thin (a cap of 2 to 6 degrees, say) and that this step cuts near one of its
# thin corners keeps a strip: its two sides run on from the cut's two crossings, a fraction of a snap cap
# apart, and part at the corner's few degrees. Every triangulation of the strip's own corners has a needle
# whose tip, far from the cut, sees the short cut edge under 1 degree, and no flip, cap split or Steiner point
# inside that face mends it. Rungs do: points on both sides of the strip at growing distances from the corner
# where the sides meet (each gap a few times the strip's width there), joined across by flips. The sides are
# the root's edges, so the faces beyond them are split at the same points, and they too must come out no
# thinner. The same holds where the cut ends on one side of a thin corner, a little way from it (the strip's
# narrow end is then the piece of that side between the corner and the cut), and where a side is the cut
# itself: it is split too, and stays cut piece by piece.

_RUNG_RATIOS = np.array([24.0, 12.0, 6.0])  # rung gaps, in strip widths: the fewest rungs first
_MAX_RUNGS = 8
_MAX_NEEDLES = 4  # most needles one step tries to mend


@njit(cache=True, nogil=True)
def _rail(lf_v, lf_alive, lf_root, nlf, cut, ncut, f, a, x):
    """The side of the strip from vertex a: walk around a from face f's edge a -> x across uncut edges into
    faces of f's root, to the first edge a -> y that is cut or has a face of another root beyond it. Returns
    y, or -1 when an uncut edge has no face beyond it in the local mesh (a split would leave a T-junction) or
    the walk goes on too long."""
    cur = f
    y = x
    for _ in range(6):
        if _is_cut(cut, ncut, a, y):
            return y
        g = -1
        for h in range(nlf):
            if h != cur and lf_alive[h] and _face_edge_slot(lf_v, h, a, y) >= 0:
                g = h
                break
        if g < 0:
            return -1
        if lf_root[g] != lf_root[cur]:
            return y
        z = -1
        for i in range(3):
            if lf_v[g, i] != a and lf_v[g, i] != y:
                z = lf_v[g, i]
        cur = g
        y = z
    return -1


@njit(cache=True, nogil=True)
def _has_new(lf_v, h, n0):
    """Whether face h has a vertex made since the local mesh had ``n0`` vertices."""
    return lf_v[h, 0] >= n0 or lf_v[h, 1] >= n0 or lf_v[h, 2] >= n0


@njit(cache=True, nogil=True)
def _split_rail(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, u, w, xs, nx, on,
                non, rf, nrf, cut, ncut_box):
    """Split edge u -> w at distances ``xs[:nx]`` from u, one point after the other. ``on[:non]`` are the faces
    on the edge, in increasing order (scratch: it ends holding those on the last piece); the faces made are
    appended to ``rf[:nrf]``. A cut edge stays cut piece by piece (``cut[:ncut_box[0]]``). Returns the new
    count of ``rf``, or a negative status on a full buffer."""
    elen = _dist(lv_pos[u], lv_pos[w])
    kc = -1
    for k in range(ncut_box[0]):
        if (cut[k, 0] == u and cut[k, 1] == w) or (cut[k, 0] == w and cut[k, 1] == u):
            kc = k
    done = 0.0
    for k in range(nx):
        n1 = cnt[1]
        xv = _split_edge_of(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, on, non,
                            u, w, (xs[k] - done) / (elen - done))
        if xv == -1:
            return FULL_FACES
        if xv == -2:
            return FULL_VERTICES
        if kc >= 0:
            cut[kc, 0] = u
            cut[kc, 1] = xv
            if not _add_cut(cut, ncut_box, xv, w, cut[kc, 2]):
                return FULL_CUTS
            kc = ncut_box[0] - 1
        # the rest of the edge, xv -> w, is on one of each split face's two halves
        m = 0
        for j in range(non):
            if _face_edge_slot(lf_v, on[j], xv, w) >= 0:
                on[m] = on[j]
                m += 1
        for h in range(n1, cnt[1]):
            rf[nrf] = h
            nrf += 1
            if _face_edge_slot(lf_v, h, xv, w) >= 0:
                on[m] = h
                m += 1
        non = m
        u = xv
        done = xs[k]
    return nrf


@njit(cache=True, nogil=True)
def _try_rungs(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut_box,
               a, ya, b, yb, xa, xb, nx, rf, nrf, before):
    """Split the strip's sides a -> ya and b -> yb at distances ``xa[:nx]`` from a and ``xb[:nx]`` from b, then
    flip the edges opposite the new vertices where that raises the smallest angle (within one root, as _try_cap
    does; a cut side stays cut, ``cut[:ncut_box[0]]``).
    ``rf[:nrf]`` are the alive faces of the roots on either side of the two sides, in increasing order, and
    ``before`` the score of those on the sides; every face the try changes or makes is among them, or is
    appended. Returns what _try_cap returns, for the faces at the new vertices."""
    n0 = cnt[0]
    on = np.empty(2 * nx + 2, np.int64)
    for side in range(2):
        u = a if side == 0 else b
        w = ya if side == 0 else yb
        non = 0
        for j in range(nrf):
            if _face_edge_slot(lf_v, rf[j], u, w) >= 0:
                on[non] = rf[j]
                non += 1
        nrf = _split_rail(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, u, w,
                          xa if side == 0 else xb, nx, on, non, rf, nrf, cut, ncut_box)
        if nrf < 0:
            return 0, float(nrf), False
    for _ in range(8):
        flipped = False
        for j in range(nrf):
            h = rf[j]
            if not lf_changed[h]:
                continue
            for i in range(3):
                xv = lf_v[h, i]
                if xv < n0:
                    continue
                p = lf_v[h, (i + 1) % 3]
                q = lf_v[h, (i + 2) % 3]
                if _is_cut(cut, ncut_box[0], p, q):
                    continue
                g = -1
                jg = -1
                for k in range(nrf):
                    jg = _edge_corner(lf_v, rf[k], p, q)
                    if jg >= 0:
                        g = rf[k]
                        break
                if g < 0 or not lf_changed[g] or lf_root[g] != lf_root[h]:
                    continue
                c = lf_v[g, (jg + 2) % 3]
                if c == xv or _has_edge_among(lf_v, rf, nrf, xv, c):
                    continue
                if not _flip_improves(_pt(lv_pos, p), _pt(lv_pos, q), _pt(lv_pos, xv), _pt(lv_pos, c)):
                    continue
                if not _has_new(lf_v, g, n0):
                    before += _thin_score(_pt(lv_pos, q), _pt(lv_pos, p), _pt(lv_pos, c), _SIN_1DEG)
                _flip(lf_v, lf_bary, h, (i + 1) % 3, g, jg)
                flipped = True
                break
        if not flipped:
            break
    after, worst = _score_faces(lv_pos, lf_v, rf, nrf, _SIN_1DEG, n0)
    return after - before, worst, after == 0


@njit(cache=True, nogil=True)
def _rung_distances(pa, pya, pb, pyb, sd, ratio, xa, xb):
    """Where to put the rungs along sides a -> ya and b -> yb of a strip that widens away from ab: at distances
    r from the corner where the sides' lines meet (the nearest points of the two lines), each gap ``ratio``
    times the strip's width there (r times the sine of the angle between the sides) and at least sd, up to 3/4
    of either side; about parallel sides are a strip as wide as ab. ``xa`` and ``xb`` get the distances from a
    and from b. Returns how many (0 when the sides do not part)."""
    la = _dist(pa, pya)
    lb = _dist(pb, pyb)
    da = np.empty(3)
    db = np.empty(3)
    w = np.empty(3)
    for k in range(3):
        da[k] = (pya[k] - pa[k]) / la
        db[k] = (pyb[k] - pb[k]) / lb
        w[k] = pa[k] - pb[k]
    c = _dot(da, db)
    if c <= 0.0:
        return 0
    den = 1.0 - c * c
    if den < 1e-6:
        oa = 0.0
        ob = 0.0
        sin = 0.0
        width = _dist(pa, pb)
    else:
        d = _dot(da, w)
        e = _dot(db, w)
        oa = -(c * e - d) / den  # how far behind a and b the corner is, along their sides
        ob = -(e - c * d) / den
        if oa < -1e-9 * la or ob < -1e-9 * lb:
            return 0  # the sides meet ahead: the strip narrows
        oa = max(oa, 0.0)
        ob = max(ob, 0.0)
        sin = np.sqrt(den)
        width = 0.0
    r = max(oa, ob)
    n = 0
    while n < xa.shape[0]:
        r += max(ratio * max(r * sin, width), sd)
        if r - oa > 0.75 * la or r - ob > 0.75 * lb:
            break
        xa[n] = r - oa
        xb[n] = r - ob
        n += 1
    return n


@njit(cache=True, nogil=True)
def _fix_needles(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut_box,
                 snap_base, snap_rel, snap_cap):
    """Mend changed faces under 1 degree with rungs (see above) across the strip from their shortest edge,
    where a try leaves fewer faces under 1 degree. A cut side stays cut: ``cut[:ncut_box[0]]`` is kept up to
    date. Returns 0, or a negative status on a full buffer."""
    tries = 0
    f = 0
    while f < cnt[1] and tries < _MAX_NEEDLES:
        if not lf_alive[f] or not lf_changed[f]:
            f += 1
            continue
        ff = f
        f += 1
        if _sin_min_angle(_pt(lv_pos, lf_v[ff, 0]), _pt(lv_pos, lf_v[ff, 1]), _pt(lv_pos, lf_v[ff, 2])) >= _SIN_1DEG:
            continue
        # the shortest edge a -> b, opposite the needle's tip
        i0 = 0
        lmin = 1e300
        for i in range(3):
            le = _dist(lv_pos[lf_v[ff, i]], lv_pos[lf_v[ff, (i + 1) % 3]])
            if le < lmin:
                lmin = le
                i0 = i
        a = lf_v[ff, i0]
        b = lf_v[ff, (i0 + 1) % 3]
        tip = lf_v[ff, (i0 + 2) % 3]
        n1 = cnt[1]
        ncut = ncut_box[0]
        ya = _rail(lf_v, lf_alive, lf_root, n1, cut, ncut, ff, a, tip)
        yb = _rail(lf_v, lf_alive, lf_root, n1, cut, ncut, ff, b, tip)
        if ya < 0 or yb < 0 or ya == yb or ya == b or yb == a:
            continue
        tries += 1
        n0 = cnt[0]
        xa = np.empty(_MAX_RUNGS)  # (here, not per step: most steps have no needle)
        xb = np.empty(_MAX_RUNGS)
        # the faces of the roots on either side of the strip's two sides (a try changes no other face), their
        # saved state, and the score of those on the sides: the same for every try
        roots = np.full(4, -1, np.int64)
        nroots = 0
        before = 0
        for h in range(n1):
            if lf_alive[h] and (_face_edge_slot(lf_v, h, a, ya) >= 0 or _face_edge_slot(lf_v, h, b, yb) >= 0):
                before += _thin_score(_pt(lv_pos, lf_v[h, 0]), _pt(lv_pos, lf_v[h, 1]), _pt(lv_pos, lf_v[h, 2]),
                                      _SIN_1DEG)
                known = False
                for k in range(nroots):
                    known = known or roots[k] == lf_root[h]
                if not known and nroots < 4:
                    roots[nroots] = lf_root[h]
                    nroots += 1
        rf = np.empty(n1 + 4 * _MAX_RUNGS + 4, np.int64)
        nrf0 = 0
        for h in range(n1):
            if lf_alive[h]:
                for k in range(nroots):
                    if lf_root[h] == roots[k]:
                        rf[nrf0] = h
                        nrf0 += 1
                        break
        sv = np.empty((nrf0, 5), np.int64)
        sv_bary = np.empty((nrf0, 3, 3))
        for j in range(nrf0):
            _save_face(lf_v, lf_bary, lf_changed, rf[j], sv, sv_bary, j)
        sv_cut = cut[:ncut].copy()
        sd = _snap_dist(min(_dist(lv_pos[a], lv_pos[ya]), _dist(lv_pos[b], lv_pos[yb])), snap_base, snap_rel,
                        snap_cap)
        # the last ratio with rungs (their distances depend on the sides alone): a best try made last is kept as
        # it is, not undone and made again
        last = -1
        for r in range(_RUNG_RATIOS.shape[0]):
            if _rung_distances(lv_pos[a], lv_pos[ya], lv_pos[b], lv_pos[yb], sd, _RUNG_RATIOS[r], xa, xb) > 0:
                last = r
        best_d = 0
        best_q = -1.0
        best_r = -1
        kept = False
        for r in range(_RUNG_RATIOS.shape[0]):
            nx = _rung_distances(lv_pos[a], lv_pos[ya], lv_pos[b], lv_pos[yb], sd, _RUNG_RATIOS[r], xa, xb)
            if nx == 0:
                continue
            dk, qk, clean = _try_rungs(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed,
                                       cnt, cut, ncut_box, a, ya, b, yb, xa, xb, nx, rf, nrf0, before)
            if qk < 0.0:
                return int(qk)
            if dk < best_d or (dk == best_d and best_r >= 0 and qk > best_q):
                best_d = dk
                best_q = qk
                best_r = r
            if best_r == r and (r == last or (clean and dk < 0)):
                kept = True  # the best try, and no other comes after it
                break
            _undo(lf_v, lf_alive, lf_bary, lf_changed, cnt, sv, sv_bary, nrf0, n0, n1)
            cut[:ncut] = sv_cut
            ncut_box[0] = ncut
            if clean and dk < 0:
                break  # no thin face at the new vertices: nothing later can do better
        if best_r >= 0 and not kept:
            nx = _rung_distances(lv_pos[a], lv_pos[ya], lv_pos[b], lv_pos[yb], sd, _RUNG_RATIOS[best_r], xa, xb)
            r = _try_rungs(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut,
                           ncut_box, a, ya, b, yb, xa, xb, nx, rf, nrf0, before)[1]
            if r < 0.0:
                return int(r)
    return 0


# ----------------------------------------------------------------------------------------------------------
# Splitting vertices along cut edges (width 0).


@njit(cache=True, nogil=True)
def _is_cut(cut, ncut, a, b):
    for k in range(ncut):
        if (cut[k, 0] == a and cut[k, 1] == b) or (cut[k, 0] == b and cut[k, 1] == a):
            return True
    return False


_CUT_NB = 8


@njit(cache=True, nogil=True)
def _cut_neighbours(cut, ncut, nlv):
    """Per vertex, up to _CUT_NB vertices it shares a cut edge with (count -1 where that overflowed)."""
    nb = np.empty((nlv, _CUT_NB), np.int64)
    nnb = np.zeros(nlv, np.int64)
    for k in range(ncut):
        for e in range(2):
            a = cut[k, e]
            b = cut[k, 1 - e]
            if nnb[a] < 0:
                continue
            if nnb[a] >= _CUT_NB:
                nnb[a] = -1
                continue
            nb[a, nnb[a]] = b
            nnb[a] += 1
    return nb, nnb


@njit(cache=True, nogil=True)
def _is_cut_nb(nb, nnb, cut, ncut, a, b):
    # a vertex made after the table (a Steiner point) is not in it: look it up the slow way
    if a >= nnb.shape[0] or nnb[a] < 0:
        return _is_cut(cut, ncut, a, b)
    for i in range(nnb[a]):
        if nb[a, i] == b:
            return True
    return False


@njit(cache=True, nogil=True)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, nogil=True)
def _split_fans(lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt, cut, ncut, planes, lip_v, lip_dir,
                nlip_box):
    """Give every fan of faces around a cut vertex, separated by cut edges, its own vertex."""
    nlv = cnt[0]
    nlf = cnt[1]
    on_cut = np.zeros(nlv, np.bool_)
    for k in range(ncut):
        on_cut[cut[k, 0]] = True
        on_cut[cut[k, 1]] = True
    nb, nnb = _cut_neighbours(cut, ncut, nlv)
    # faces around each cut vertex, gathered in one pass over the faces
    nfan = np.zeros(nlv, np.int64)
    for f in range(nlf):
        if lf_alive[f]:
            for i in range(3):
                if on_cut[lf_v[f, i]]:
                    nfan[lf_v[f, i]] += 1
    start = np.zeros(nlv + 1, np.int64)
    for v in range(nlv):
        start[v + 1] = start[v] + nfan[v]
    fill = start[:nlv].copy()
    fan_all = np.empty(start[nlv], np.int64)
    corner_all = np.empty(start[nlv], np.int64)
    for f in range(nlf):
        if lf_alive[f]:
            for i in range(3):
                v = lf_v[f, i]
                if on_cut[v]:
                    fan_all[fill[v]] = f
                    corner_all[fill[v]] = i
                    fill[v] += 1
    fan = np.empty(nlf, np.int64)
    parent = np.empty(nlf, np.int64)
    corner = np.empty(nlf, np.int64)
    cen = np.empty(3)
    for v in range(nlv):
        if not on_cut[v]:
            continue
        nf = 0
        for q in range(start[v], start[v + 1]):
            fan[nf] = fan_all[q]
            corner[nf] = corner_all[q]
            nf += 1
        for i in range(nf):
            parent[i] = i
        # join faces across shared, uncut edges at v
        for i in range(nf):
            fi = fan[i]
            ci = corner[i]
            for side in range(2):
                w = lf_v[fi, (ci + 1 + side) % 3]
                if _is_cut_nb(nb, nnb, cut, ncut, v, w):
                    continue
                for j in range(i + 1, nf):
                    fj = fan[j]
                    if _face_edge_slot(lf_v, fj, v, w) >= 0:
                        ri = _find(parent, i)
                        rj = _find(parent, j)
                        if ri != rj:
                            parent[rj] = ri
        # lip direction: the side of the cut plane the fan lies on
        pl = -1
        for k in range(ncut):
            if cut[k, 0] == v or cut[k, 1] == v:
                pl = cut[k, 2]
                break
        first_root = -1
        ngroups = 0
        for i in range(nf):
            r = _find(parent, i)
            if r != i:
                continue
            ngroups += 1
        if ngroups < 2:
            continue
        for i in range(nf):
            r = _find(parent, i)
            if r != i:
                continue
            # side of this fan: sign of the summed centroid distances of its faces
            ssum = 0.0
            for j in range(nf):
                if _find(parent, j) != r:
                    continue
                fj = fan[j]
                for k in range(3):
                    cen[k] = (lv_pos[lf_v[fj, 0], k] + lv_pos[lf_v[fj, 1], k] + lv_pos[lf_v[fj, 2], k]) / 3.0
                ssum += planes[pl, 0] * cen[0] + planes[pl, 1] * cen[1] + planes[pl, 2] * cen[2] - planes[pl, 3]
            sign = 1.0 if ssum >= 0.0 else -1.0
            if first_root < 0:
                first_root = r
                target = v
            else:
                target = _new_vertex(lv_pos, lv_glob, cnt, lv_pos[v])
                if target < 0:
                    return FULL_VERTICES
                for j in range(nf):
                    if _find(parent, j) == r:
                        lf_v[fan[j], corner[j]] = target
                        lf_changed[fan[j]] = True
            k = nlip_box[0]
            if k < lip_v.shape[0]:
                lip_v[k] = target
                for m in range(3):
                    lip_dir[k, m] = sign * planes[pl, m]
                nlip_box[0] = k + 1
    return 0


# ----------------------------------------------------------------------------------------------------------
# Straight lips: points that only split a straight stretch of the tear's edge are dropped.
#
# A stroke torn in small steps leaves a point on each lip where one step ended and the next began (the tip of
# a width-0 tear, the mitred ends of a gap's boxes), and a crossing of an edge that an earlier step made inside
# an input face. Along a straight stroke these points lie on a straight lip. Faces fanned to them from the one
# vertex across a narrow piece grow thinner with every step, down to slivers no flip or Steiner point mends,
# because every point on the lip must keep a face. Such a point is dropped: its faces are replaced by the best
# triangulation of the polygon around it. It must not be a vertex of the tissue as the engine got it, its
# faces must all come from one input face and lie in one plane, and it must lie within a snap cap of the
# straight line between its two neighbours along the lip (a blade tip may have snapped onto an edge). Beside
# a gap, that line must pass on the tissue's side of it, so the gap only grows. A point the tear made inside
# the tissue (a tip of a cut that did not split there, a point of an earlier pass), whose faces come from one
# input face and lie in one plane, is dropped too where a face around it is under 1 degree and the polygon's
# best triangulation is better. The new faces' corners lie in the plane of their root, within that input
# face, possibly outside the root itself (limited by bary_out, below).

_MAX_LINK = 24  # most faces around a point the pass drops
_BARY_IN = 1e-9  # how far outside its root (in barycentric terms) a corner this step made may lie
# How far outside its root a corner may lie, where the tissue carries normals or skin weights (plan_step's
# bary_out; no limit otherwise): extrapolating from a root's corners is exact for attributes linear across the
# input face, but renormalised normals and top-4 skin weights drift with the distance. On a coarse sphere's
# vertex normals, corners at one vertex disagreed by up to 1.25 degrees with no limit, 0.08 with this one; a
# straight stroke in 60 steps keeps 116 lip vertices instead of 85, for one step's 82.
BARY_OUT_RENORMALISED = 3.0


@njit(cache=True, nogil=True)
def _best_triangulation(px, py, m, tri, best, arg, stack):
    """The triangulation of polygon P (2-D, counter-clockwise, m corners) whose smallest angle is largest, by
    dynamic programming over its diagonals. Writes its m - 2 faces to ``tri`` as corner indices and returns the
    sine of that angle; -1 when no triangulation has every face counter-clockwise and not flat. (Faces that are
    all counter-clockwise tile the polygon exactly: their winding numbers add up to the polygon's.) ``best``,
    ``arg`` (at least m x m) and ``stack`` (m x 2) are scratch."""
    for i in range(m):
        for j in range(m):
            best[i, j] = -1.0
            arg[i, j] = -1
    for i in range(m - 1):
        best[i, i + 1] = 2.0
    for span in range(2, m):
        for i in range(m - span):
            j = i + span
            for k in range(i + 1, j):
                q = min(best[i, k], best[k, j])
                if q <= best[i, j]:
                    continue
                ax = px[k] - px[i]
                ay = py[k] - py[i]
                bx = px[j] - px[i]
                by = py[j] - py[i]
                cr = ax * by - ay * bx
                if cr <= 0.0:
                    continue
                cx = px[j] - px[k]
                cy = py[j] - py[k]
                la = np.sqrt(ax * ax + ay * ay)
                lb = np.sqrt(bx * bx + by * by)
                lc = np.sqrt(cx * cx + cy * cy)
                t = cr * min(la, min(lb, lc)) / (la * lb * lc)
                if t <= _SIN_FLAT:
                    continue
                q = min(q, t)
                if q > best[i, j]:
                    best[i, j] = q
                    arg[i, j] = k
    if arg[0, m - 1] < 0:
        return -1.0
    # read the faces back off the table
    stack[0, 0] = 0
    stack[0, 1] = m - 1
    ns = 1
    nt = 0
    while ns > 0:
        ns -= 1
        i = stack[ns, 0]
        j = stack[ns, 1]
        if j - i < 2:
            continue
        k = arg[i, j]
        tri[nt, 0] = i
        tri[nt, 1] = k
        tri[nt, 2] = j
        nt += 1
        stack[ns, 0] = i
        stack[ns, 1] = k
        stack[ns + 1, 0] = k
        stack[ns + 1, 1] = j
        ns += 2
    return best[0, m - 1]


@njit(cache=True, nogil=True)
def _lip_fan(lf_v, lf_alive, start, vf, since, nlf, v, fan, link, lv_pos):
    """The faces around local vertex v in order (see :func:`_faces_around`), when they make one fan: the faces
    go to ``fan`` and the polygon around v to ``link`` (the fan's first face's next corner after v, then every
    face's last corner; a closed fan, around a vertex inside the tissue, ends where it began). Returns the
    number of faces; 0 when they are not one fan, too many, or a closed fan without a face under 1 degree."""
    nf = _faces_around(lf_v, lf_alive, start, vf, since, nlf, v, fan)
    if nf < 2:
        return 0
    # a closed fan (v inside the tissue, as most vertices are) has the same corners after v as before it
    sa = 0
    sb = 0
    xa = 0
    xb = 0
    for i in range(nf):
        c, a, b = _opposite(lf_v, fan[i], v)
        sa += a
        sb += b
        xa ^= a
        xb ^= b
    closed = sa == sb and xa == xb
    if closed:
        # inside the tissue: only a fan with a sliver is worth ordering
        worst = 1.0
        for i in range(nf):
            worst = min(worst, _sin_min_angle(_pt(lv_pos, lf_v[fan[i], 0]), _pt(lv_pos, lf_v[fan[i], 1]),
                                              _pt(lv_pos, lf_v[fan[i], 2])))
        if worst >= _SIN_1DEG:
            return 0
    # the first face: its corner after v is no face's corner before v (any face, for a closed fan)
    first = -1
    for i in range(nf):
        c, a, b = _opposite(lf_v, fan[i], v)
        starts = True
        for j in range(nf):
            if j != i:
                c2, a2, b2 = _opposite(lf_v, fan[j], v)
                if b2 == a:
                    starts = False
                    break
        if starts:
            if first >= 0:
                return 0  # more than one fan
            first = i
    if first < 0:
        if not closed:
            return 0
        first = 0
    elif closed:
        return 0
    h = fan[first]
    fan[first] = fan[0]
    fan[0] = h
    c, a, b = _opposite(lf_v, fan[0], v)
    link[0] = a
    link[1] = b
    for i in range(1, nf):
        found = -1
        for j in range(i, nf):
            c2, a2, b2 = _opposite(lf_v, fan[j], v)
            if a2 == link[i]:
                found = j
                break
        if found < 0:
            return 0
        h = fan[found]
        fan[found] = fan[i]
        fan[i] = h
        c2, a2, b2 = _opposite(lf_v, fan[i], v)
        link[i + 1] = b2
    if (link[nf] == link[0]) != closed:
        return 0
    return nf


@njit(cache=True, nogil=True)
def _mark_corners(lf_v, sel, nlf, out):
    """Set ``out`` at the corners of every face f < nlf with ``sel[f]``."""
    for f in range(nlf):
        if sel[f]:
            for i in range(3):
                out[lf_v[f, i]] = True


@njit(cache=True, nogil=True)
def _faces_around(lf_v, lf_alive, start, vf, since, nlf, x, out):
    """The alive faces at local vertex x into ``out``: those :func:`_vertex_faces` listed, and those made since
    (faces ``since`` to ``nlf``). Returns their number; 0 when there are more than ``out`` holds."""
    n = 0
    for r in range(start[x], start[x + 1]):
        f = vf[r]
        if lf_alive[f]:
            if n >= out.shape[0]:
                return 0
            out[n] = f
            n += 1
    for f in range(since, nlf):
        if lf_alive[f] and (lf_v[f, 0] == x or lf_v[f, 1] == x or lf_v[f, 2] == x):
            if n >= out.shape[0]:
                return 0
            out[n] = f
            n += 1
    return n


@njit(cache=True, nogil=True)
def _faces_on_edge(lf_v, fs, n, a, b):
    """How many of the faces ``fs[:n]`` have edge {a, b}."""
    k = 0
    for r in range(n):
        if _face_edge_slot(lf_v, fs[r], a, b) >= 0:
            k += 1
    return k


@njit(cache=True, nogil=True)
def _try_drop(vertex_pos, face_vert, cand, face_origin, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
              lf_changed, cnt, start, vf, since, v, fan, nf, link, straight, flat, shrink_only, bary_out,
              scratch_f, scratch_i, tri, fs):
    """Drop local vertex v, whose fan ``fan[:nf]`` has the polygon ``link[:nf + 1]`` around it, when its faces
    come from one input face and lie in one plane, and the polygon's best triangulation has no smaller angle
    than the fan (or none under 3 degrees) and no more faces under 1 degree. An open fan's v must lie on the
    straight line between the polygon's ends; a closed fan's polygon ends where it began, and its triangulation
    must do better. Returns whether it did."""
    origin = face_origin[cand[lf_root[fan[0]]]]
    for i in range(1, nf):
        if face_origin[cand[lf_root[fan[i]]]] != origin:
            return False
    closed = link[nf] == link[0]
    pv = _pt(lv_pos, v)
    p0 = _pt(lv_pos, link[0])
    p1 = _pt(lv_pos, link[nf])
    d, t = _point_segment_dist(pv, p0, p1)
    if not closed and (d > straight or t <= 0.0 or t >= 1.0):
        return False
    # the fan's plane and its smallest angle
    nx = 0.0
    ny = 0.0
    nz = 0.0
    q_old = 1.0
    thin_old = 0  # the fan's faces under 1 degree
    for i in range(nf):
        pa = _pt(lv_pos, link[i])
        pb = _pt(lv_pos, link[i + 1])
        cr = _cross(pv, pa, pb)
        nx += cr[0]
        ny += cr[1]
        nz += cr[2]
        q = _sin_min_angle(pv, pa, pb)
        q_old = min(q_old, q)
        if q < _SIN_OK:
            thin_old += 1
    ln = np.sqrt(nx * nx + ny * ny + nz * nz)
    if ln <= 0.0:
        return False
    nx /= ln
    ny /= ln
    nz /= ln
    if shrink_only and not closed and d > flat:
        # the polygon's closing edge must pass on v's inner side: the tissue gives up the sliver between them
        # (the gap grows by it), and never reaches across v into the gap
        cr = _cross(p1, p0, pv)
        if cr[0] * nx + cr[1] * ny + cr[2] * nz > 0.0:
            return False
    ex = p0[0] - pv[0]
    ey = p0[1] - pv[1]
    ez = p0[2] - pv[2]
    le = np.sqrt(ex * ex + ey * ey + ez * ez)
    ex /= le
    ey /= le
    ez /= le
    fx = ny * ez - nz * ey
    fy = nz * ex - nx * ez
    fz = nx * ey - ny * ex
    m = nf if closed else nf + 1  # a closed polygon's last corner is its first
    px = scratch_f[0]
    py = scratch_f[1]
    for i in range(m):
        x = lv_pos[link[i], 0] - pv[0]
        y = lv_pos[link[i], 1] - pv[1]
        z = lv_pos[link[i], 2] - pv[2]
        if abs(x * nx + y * ny + z * nz) > flat:
            return False
        px[i] = x * ex + y * ey + z * ez
        py[i] = x * fx + y * fy + z * fz
    q_new = _best_triangulation(px, py, m, tri, scratch_f[2:], scratch_i, scratch_i[m:])
    if q_new < min(q_old, _SIN_GOOD) or (closed and q_new <= q_old):
        return False
    if q_new < _SIN_OK:
        # a polygon around a sliver that no triangulation keeps above 1 degree: dropping v may raise the
        # smallest angle and still leave more faces under 1 degree than its fan had
        thin_new = 0
        for k in range(m - 2):
            if _sin_min_angle(_pt(lv_pos, link[tri[k, 0]]), _pt(lv_pos, link[tri[k, 1]]),
                              _pt(lv_pos, link[tri[k, 2]])) < _SIN_OK:
                thin_new += 1
        if thin_new > thin_old:
            return False
    nlf = cnt[1]
    if nlf + m - 2 > lf_v.shape[0]:
        return False
    home = scratch_i[0]  # per polygon corner made by this step: whether it keeps a home (below)
    if m == 3:
        # the one face left may not have no neighbour (a fragment the tear cut out stays as it is)
        attached = False
        for e in range(3 if closed else 2):
            a = link[e]
            b = link[(e + 1) % 3]
            na = _faces_around(lf_v, lf_alive, start, vf, since, nlf, a, fs)
            if _faces_on_edge(lf_v, fs, na, a, b) >= 2:
                attached = True
        if not attached:
            return False
    for i in range(m):
        x = link[i]
        n = _faces_around(lf_v, lf_alive, start, vf, since, nlf, x, fs)
        # no new edge may exist already (the polygon's closing edge, or a diagonal): faces at x would have it
        for k in range(m - 2):
            for e in range(3):
                if tri[k, e] == i:
                    j = tri[k, (e + 1) % 3]
                    side = j - i == 1 or (closed and i - j == m - 1)
                    if not side and _has_edge_among(lf_v, fs, n, x, link[j]):
                        return False
        # no corner may keep one face where it had more: that face would hang by one edge, and the next cut
        # near it would cut it off
        after = n
        for j in range(nf):
            if lf_v[fan[j], 0] == x or lf_v[fan[j], 1] == x or lf_v[fan[j], 2] == x:
                after -= 1
        for k in range(m - 2):
            if tri[k, 0] == i or tri[k, 1] == i or tri[k, 2] == i:
                after += 1
        if after < 2 and after < n:
            return False
        # a vertex this step made must be first written in a face whose root it lies in (see _homes_first): its
        # attributes, skin influences and particles come from its first written corner. It has a home if it
        # keeps a face whose root holds every corner the step made (nothing then keeps the record from writing
        # that face first)
        home[i] = 0
        if lv_glob[x] < 0:
            for r in range(n):
                f = fs[r]
                inside_fan = False
                for j in range(nf):
                    if fan[j] == f:
                        inside_fan = True
                        break
                if not inside_fan and _holds_new(lf_v, lf_bary, lv_glob, f):
                    home[i] = 1
                    break
    # each new face takes the root (among the fan's) its corners lie least far outside of, corners this step
    # made too where each has a home (above); a face one of them would need as its home must hold them all.
    # Within one input face, extrapolated coordinates give linear attributes exactly; bary_out limits them for
    # renormalised ones
    bary = scratch_f[0, :3]  # px and py are done with
    troot = fs
    for k in range(m - 2):
        homeless = False  # a corner of this face needs it as its home
        for e in range(3):
            if lv_glob[link[tri[k, e]]] < 0 and home[tri[k, e]] == 0:
                homeless = True
        best_r = -1
        best_out = np.inf
        for i in range(nf):
            r = lf_root[fan[i]]
            g = cand[r]
            pa = vertex_pos[face_vert[g, 0]]
            pb = vertex_pos[face_vert[g, 1]]
            pc = vertex_pos[face_vert[g, 2]]
            worst = 0.0
            new_out = False
            for e in range(3):
                x = link[tri[k, e]]
                if not _barycentric(lv_pos[x], pa, pb, pc, bary):
                    worst = np.inf
                    break
                if lv_glob[x] < 0 and _outside(bary) > _BARY_IN:
                    new_out = True
                worst = max(worst, _beyond(bary))
            if homeless and new_out:
                worst = np.inf
            if worst < best_out:
                best_out = worst
                best_r = i
        if best_r < 0 or best_out > bary_out:
            return False
        troot[k] = fan[best_r]
    for i in range(nf):
        lf_alive[fan[i]] = False
        lf_changed[fan[i]] = True
    for k in range(m - 2):
        g = _new_face(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, troot[k], link[tri[k, 0]],
                      link[tri[k, 1]], link[tri[k, 2]])
        r = cand[lf_root[g]]
        pa = vertex_pos[face_vert[r, 0]]
        pb = vertex_pos[face_vert[r, 1]]
        pc = vertex_pos[face_vert[r, 2]]
        for e in range(3):
            _barycentric(lv_pos[lf_v[g, e]], pa, pb, pc, bary)
            for c in range(3):
                lf_bary[g, e, c] = bary[c]
    return True


@njit(cache=True, nogil=True)
def _drop_straight_points(vertex_pos, face_vert, cand, face_origin, first_new, lv_pos, lv_glob, lf_v, lf_alive,
                          lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut, planes, boxes, nboxes, lo, hi,
                          near, straight, flat, bary_out):
    """Drop every point that only splits a straight stretch of a lip, and every point inside the tissue a
    sliver is fanned to (see above), among the vertices of the faces this step changed and of its cut. Vertices
    of the tissue as the engine got it (slots under ``first_new``) stay."""
    fan = np.empty(_MAX_LINK, np.int64)
    link = np.empty(_MAX_LINK + 1, np.int64)
    # scratch for _try_drop, made when a point first gets that far (most steps have none)
    scratch_f = np.empty((1, 1))
    scratch_i = np.empty((1, 1), np.int64)
    tri = np.empty((1, 3), np.int64)
    fs = np.empty(1, np.int64)
    since = cnt[1]  # faces from here on are the drops' own; those before are listed at each vertex (below)
    nlv = cnt[0]
    # first the vertices of faces the step changed (removed ones too) and of its cut (a cut vertex's first fan
    # keeps it, and may be a fan of faces the step left as they were), then those around each point dropped
    look = np.zeros(nlv, np.bool_)
    _mark_corners(lf_v, lf_changed, cnt[1], look)
    for k in range(ncut):
        look[cut[k, 0]] = True
        look[cut[k, 1]] = True
    gone = np.zeros(nlv, np.bool_)
    start, vf = _vertex_faces(lf_v, lf_alive, nlv, since)
    for _round in range(4):
        again = np.zeros(nlv, np.bool_)
        dropped = False
        for v in range(nlv):
            if not look[v] or again[v] or gone[v]:
                continue
            if 0 <= lv_glob[v] < first_new:
                continue
            if not _all_faces_local(lv_pos, lv_glob, v, planes, boxes, nboxes, lo, hi, near):
                continue
            nf = _lip_fan(lf_v, lf_alive, start, vf, since, cnt[1], v, fan, link, lv_pos)
            if nf == 0:
                continue
            if fs.shape[0] == 1:
                scratch_f = np.empty((_MAX_LINK + 3, _MAX_LINK + 1))
                scratch_i = np.empty((2 * _MAX_LINK + 2, _MAX_LINK + 1), np.int64)
                tri = np.empty((_MAX_LINK - 1, 3), np.int64)
                fs = np.empty(cnt[1], np.int64)  # faces at a vertex (drops leave fewer faces alive)
            if _try_drop(vertex_pos, face_vert, cand, face_origin, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag,
                         lf_bary, lf_changed, cnt, start, vf, since, v, fan, nf, link, straight, flat,
                         nboxes > 0, bary_out, scratch_f, scratch_i, tri, fs):
                dropped = True
                gone[v] = True
                for i in range(nf + 1):
                    again[link[i]] = True  # its faces changed: looked at in the next round
        if not dropped:
            return
        look = again


# ----------------------------------------------------------------------------------------------------------
# The step.


@njit(cache=True, nogil=True)
def _face_plane_range(vertex_pos, face_vert, f, plane):
    """Smallest and largest signed distance of face f's corners to the plane (n, d)."""
    lo = 1e300
    hi = -1e300
    for i in range(3):
        v = face_vert[f, i]
        sv = plane[0] * vertex_pos[v, 0] + plane[1] * vertex_pos[v, 1] + plane[2] * vertex_pos[v, 2] - plane[3]
        lo = min(lo, sv)
        hi = max(hi, sv)
    return lo, hi


@njit(cache=True, nogil=True)
def _box_violation(lv_pos, lf_v, f, x, cons, ncons, tol):
    """_region_violation of x, the centroid of face f, leaving out the half-spaces whose plane all three of f's
    corners lie within ``tol`` of."""
    worst = -1e300
    for j in range(ncons):
        v = cons[j, 0] * x[0] + cons[j, 1] * x[1] + cons[j, 2] * x[2] - cons[j, 3]
        if v <= worst:
            continue
        on = True
        for i in range(3):
            c = lf_v[f, i]
            if abs(cons[j, 0] * lv_pos[c, 0] + cons[j, 1] * lv_pos[c, 1] + cons[j, 2] * lv_pos[c, 2] - cons[j, 3]) \
                    >= tol:
                on = False
                break
        if not on:
            worst = v
    return worst


@njit(cache=True, nogil=True)
def _mend(vertex_pos, face_vert, cand, face_origin, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
          lf_changed, cnt, cut, ncut_box, snap_base, snap_rel, snap_cap, snap_plane, sin_steiner, cap_planes, planes,
          boxes, nboxes, lo, hi, near, bary_out):
    """The quality passes after the cut, in order: Steiner points for faces under ``sin_steiner``, cap splits
    under 3 degrees (their points kept from ``cap_planes``), apexes, rungs, flips across root edges, merges of
    close points. Returns 0, or a negative status on a full buffer."""
    r = _fix_slivers(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
                     lf_changed, cnt, cut, ncut_box[0], sin_steiner)
    if r < 0:
        return r
    r = _fix_caps(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut_box[0],
                  snap_base, snap_rel, snap_cap, _SIN_FIX, cap_planes, 2.0 * snap_plane, snap_plane)
    if r < 0:
        return r
    r = _fix_apexes(vertex_pos, face_vert, cand, face_origin, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag,
                    lf_bary, lf_changed, cnt, cut, ncut_box[0], snap_cap, bary_out)
    if r < 0:
        return r
    r = _fix_needles(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut_box,
                     snap_base, snap_rel, snap_cap)
    if r < 0:
        return r
    r = _flip_caps_across(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
                          lf_changed, cnt, cut, ncut_box[0], snap_cap)
    if r < 0:
        return r
    _merge_close_points(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_bary, lf_changed,
                        cnt, cut, ncut_box, planes, boxes, nboxes, lo, hi, near, snap_cap)
    return 0


@njit(cache=True, nogil=True)
def _faces_at(lf_v, lf_alive, nlf, x, out):
    """The alive faces with corner x into ``out``; their count, or -1 if ``out`` is too small."""
    n = 0
    for h in range(nlf):
        if lf_alive[h] and (lf_v[h, 0] == x or lf_v[h, 1] == x or lf_v[h, 2] == x):
            if n >= out.shape[0]:
                return -1
            out[n] = h
            n += 1
    return n


@njit(cache=True, nogil=True)
def _corner_of(lf_v, h, x):
    for i in range(3):
        if lf_v[h, i] == x:
            return i
    return -1


@njit(cache=True, nogil=True)
def _on_boundary(lf_v, fs, n, x):
    """Whether an edge at x has one face only among faces ``fs[:n]`` (all the faces at x)."""
    for r in range(n):
        h = fs[r]
        i = _corner_of(lf_v, h, x)
        for z in (lf_v[h, (i + 1) % 3], lf_v[h, (i + 2) % 3]):
            m = 0
            for q in range(n):
                if _face_edge_slot(lf_v, fs[q], x, z) >= 0:
                    m += 1
            if m == 1:
                return True
    return False


@njit(cache=True, nogil=True)
def _try_merge(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_bary, lf_changed, cnt, cut,
               ncut_box, planes, boxes, nboxes, lo, hi, near, x, y, fx, fy, ba):
    """Merge point x, which this step made, into y: the faces at both go, x is y in the others. Only where the
    mesh stays a manifold (no edge gains a face, no boundary or cut is pinched), no face folds and fewer faces
    are under 1 degree. Returns whether it merged."""
    nlf = cnt[1]
    if lv_glob[x] >= 0 or not _all_faces_local(lv_pos, lv_glob, y, planes, boxes, nboxes, lo, hi, near):
        return False
    nx = _faces_at(lf_v, lf_alive, nlf, x, fx)
    ny = _faces_at(lf_v, lf_alive, nlf, y, fy)
    if nx < 0 or ny < 0:
        return False
    # the faces at both (1 or 2) and their third corners; any other common neighbour would give an edge 3 faces
    nxy = 0
    t0 = -1
    t1 = -1
    for r in range(nx):
        h = fx[r]
        if _corner_of(lf_v, h, y) >= 0:
            t = lf_v[h, 0] + lf_v[h, 1] + lf_v[h, 2] - x - y
            if nxy == 0:
                t0 = t
            else:
                t1 = t
            nxy += 1
    if nxy == 0 or nxy > 2:
        return False
    for r in range(nx):
        h = fx[r]
        if _corner_of(lf_v, h, y) >= 0:
            continue
        for i in range(3):
            z = lf_v[h, i]
            if z == x or z == t0 or z == t1:
                continue
            for q in range(ny):
                if _face_edge_slot(lf_v, fy[q], y, z) >= 0:
                    return False
    # a cut, like a boundary, may only be followed: two points on it merge along it, or where both run to a
    # third corner of a face at both (the two cut edges there become one), or where the cut ends at both (a
    # cut broken by rounding: the merge joins it)
    cx = 0
    cy = 0
    ncut = ncut_box[0]
    for k in range(ncut):
        if cut[k, 0] == x or cut[k, 1] == x:
            cx += 1
        if cut[k, 0] == y or cut[k, 1] == y:
            cy += 1
    if cx > 0 and cy > 0 and not _is_cut(cut, ncut, x, y) and not (cx == 1 and cy == 1) and not (
            t0 >= 0 and _is_cut(cut, ncut, x, t0) and _is_cut(cut, ncut, y, t0)) and not (
            t1 >= 0 and _is_cut(cut, ncut, x, t1) and _is_cut(cut, ncut, y, t1)):
        return False
    if nxy == 2 and _on_boundary(lf_v, fx, nx, x) and _on_boundary(lf_v, fy, ny, y):
        return False
    # no fold, and fewer faces under 1 degree
    before = 0
    after = 0
    py = lv_pos[y]
    for r in range(nx):
        h = fx[r]
        pa, pb, pc = lv_pos[lf_v[h, 0]], lv_pos[lf_v[h, 1]], lv_pos[lf_v[h, 2]]
        if _sin_min_angle(pa, pb, pc) < _SIN_1DEG:
            before += 1
        if _corner_of(lf_v, h, y) >= 0:
            continue
        i = _corner_of(lf_v, h, x)
        n0 = _cross(pa, pb, pc)
        qa = py if i == 0 else pa
        qb = py if i == 1 else pb
        qc = py if i == 2 else pc
        n1 = _cross(qa, qb, qc)
        if n0[0] * n1[0] + n0[1] * n1[1] + n0[2] * n1[2] <= 0.0:
            return False
        if _sin_min_angle(qa, qb, qc) < _SIN_1DEG:
            after += 1
    if after >= before:
        return False
    # merge: y's coordinates in each face's root, as a face of that root at y has them, else its projection
    for r in range(nx):
        h = fx[r]
        lf_changed[h] = True
        if _corner_of(lf_v, h, y) >= 0:
            lf_alive[h] = False
            continue
        i = _corner_of(lf_v, h, x)
        lf_v[h, i] = y
        found = False
        for q in range(ny):
            g = fy[q]
            if lf_root[g] == lf_root[h]:
                j = _corner_of(lf_v, g, y)
                for k in range(3):
                    lf_bary[h, i, k] = lf_bary[g, j, k]
                found = True
                break
        if not found:
            rt = cand[lf_root[h]]
            _barycentric(lv_pos[y], vertex_pos[face_vert[rt, 0]], vertex_pos[face_vert[rt, 1]],
                         vertex_pos[face_vert[rt, 2]], ba)
            for k in range(3):
                lf_bary[h, i, k] = ba[k]
    # the cut follows: x is y in it; the edge xy and a repeated edge go
    k = 0
    while k < ncut_box[0]:
        for c in range(2):
            if cut[k, c] == x:
                cut[k, c] = y
        a = cut[k, 0]
        b = cut[k, 1]
        if a == b or _is_cut(cut, k, a, b):
            last = ncut_box[0] - 1
            for c in range(3):
                cut[k, c] = cut[last, c]
            ncut_box[0] = last
        else:
            k += 1
    return True


@njit(cache=True, nogil=True)
def _merge_close_points(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_bary, lf_changed,
                        cnt, cut, ncut_box, planes, boxes, nboxes, lo, hi, near, snap_cap):
    """The last resort for a needle: a changed face under 1 degree whose shortest edge is shorter than a snap
    cap, its two ends points that two cuts, or a cut and a quality pass, made side by side. A point the step
    made is merged into the other end (:func:`_try_merge`); no vertex that existed moves."""
    fx = np.empty(0, np.int64)
    fy = np.empty(0, np.int64)
    ba = np.empty(3)
    for f in range(cnt[1]):
        if not lf_alive[f] or not lf_changed[f]:
            continue
        if _sin_min_angle(lv_pos[lf_v[f, 0]], lv_pos[lf_v[f, 1]], lv_pos[lf_v[f, 2]]) >= _SIN_1DEG:
            continue
        j = 0
        best = 1e300
        for i in range(3):
            d = _dist(_pt(lv_pos, lf_v[f, i]), _pt(lv_pos, lf_v[f, (i + 1) % 3]))
            if d < best:
                best = d
                j = i
        if best >= snap_cap:
            continue
        if fx.shape[0] == 0:
            fx = np.empty(64, np.int64)
            fy = np.empty(64, np.int64)
        a = lf_v[f, j]
        b = lf_v[f, (j + 1) % 3]
        if not _try_merge(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_bary, lf_changed,
                          cnt, cut, ncut_box, planes, boxes, nboxes, lo, hi, near, a, b, fx, fy, ba):
            _try_merge(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_bary, lf_changed,
                       cnt, cut, ncut_box, planes, boxes, nboxes, lo, hi, near, b, a, fx, fy, ba)


@njit(cache=True, nogil=True)
def _flip_caps_across(vertex_pos, face_vert, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary,
                      lf_changed, cnt, cut, ncut, snap_cap):
    """The last resort for a cap: a face under 1 degree, changed by the step or beside a face it changed, whose
    widest corner a lies close to the opposite edge uv, where a cannot move (an existing vertex, or one on
    another root edge) and uv is a root edge (so no pass above may flip it) or lies inside one root (where
    _improve_angles flipped it if that helped). Where a lies within ``snap_cap`` of the plane of the face across
    uv (so the surface moves by no more than a snap):
    - flip uv with that face when the quad is convex and both new faces reach 1 degree;
    - else put a point S inside the quad (u, c, v, a), in that face's plane, where its fan's smallest angle is
      largest (:func:`_place_steiner`), and fan the quad around it if every face reaches 1 degree.
    The new faces belong to the other face's root; a's barycentric coordinates there are those of its
    projection, within a snap of that root's edge (its own, in one root). Per step, on random strokes over the
    shared bunny and spot and the generated meshes, the quads inside one root took 88 faces under 1 degree to
    83, and no step wrote more. Returns 0, or a negative status on a full buffer."""
    nlf = cnt[1]
    ba = np.empty(3)
    bu = np.empty(3)
    bv = np.empty(3)
    # the faces at each vertex, listed at the first cap and again after each change (which changes them)
    start = np.zeros(1, np.int64)
    vf = np.zeros(0, np.int64)
    px = np.empty(4)
    py = np.empty(4)
    le = np.empty(4)
    sx = np.empty(16)
    sy = np.empty(16)
    tx = np.empty(16)
    ty = np.empty(16)
    for f in range(nlf):
        if not lf_alive[f]:
            continue
        if _sin_min_angle(lv_pos[lf_v[f, 0]], lv_pos[lf_v[f, 1]], lv_pos[lf_v[f, 2]]) >= _SIN_1DEG:
            continue
        i = _widest_corner(lv_pos, lf_v, f)
        a = lf_v[f, i]
        iu = (i + 1) % 3
        u = lf_v[f, iu]
        v = lf_v[f, (i + 2) % 3]
        if _is_cut(cut, ncut, u, v):
            continue
        if start.shape[0] == 1:
            start, vf = _vertex_faces(lf_v, lf_alive, cnt[0], nlf)
        g = _partner_at(lf_v, lf_alive, start, vf, u, v)
        if g < 0:
            continue
        if not lf_changed[f] and not lf_changed[g]:
            continue  # neither is the step's: a sliver an earlier step left is mended beside this step's faces
        jg = _edge_corner(lf_v, g, u, v)
        c = lf_v[g, (jg + 2) % 3]
        if c == a:
            continue
        pa, pu, pv, pc = lv_pos[a], lv_pos[u], lv_pos[v], lv_pos[c]
        n = _cross(pv, pu, pc)  # g's normal
        ln = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        if ln <= 0.0:
            continue
        if abs(n[0] * (pa[0] - pu[0]) + n[1] * (pa[1] - pu[1]) + n[2] * (pa[2] - pu[2])) > snap_cap * ln:
            continue
        rt = cand[lf_root[g]]
        r0, r1, r2 = vertex_pos[face_vert[rt, 0]], vertex_pos[face_vert[rt, 1]], vertex_pos[face_vert[rt, 2]]
        if lf_root[g] == lf_root[f]:
            for k in range(3):
                ba[k] = lf_bary[f, i, k]
        elif not _barycentric(pa, r0, r1, r2, ba):
            continue
        ju = (jg + 1) % 3
        for k in range(3):
            bu[k] = lf_bary[g, ju, k]
            bv[k] = lf_bary[g, jg, k]
        dup = False
        for r in range(start[a], start[a + 1]):
            if lf_alive[vf[r]] and _face_edge_slot(lf_v, vf[r], a, c) >= 0:
                dup = True
                break
        if not dup and _flip_improves(pu, pv, pa, pc) and _sin_min_angle(pu, pc, pa) >= _SIN_OK \
                and _sin_min_angle(pc, pv, pa) >= _SIN_OK:
            _flip(lf_v, lf_bary, f, iu, g, jg)  # f = (u, c, a), g = (c, v, a)
            # every corner in g's root: u and v as g had them (c comes from g already), a projected
            for k in range(3):
                lf_bary[f, 0, k] = bu[k]
                lf_bary[g, 1, k] = bv[k]
            lf_root[f] = lf_root[g]
            lf_changed[f] = True
            lf_changed[g] = True
            for k in range(3):
                lf_bary[f, 2, k] = ba[k]
                lf_bary[g, 2, k] = ba[k]
            start = np.zeros(1, np.int64)
            continue
        # the quad u -> c -> v -> a (counter-clockwise about g's normal) in g's plane: x along uv
        e1 = np.empty(3)
        e2 = np.empty(3)
        luv = _dist(_pt(lv_pos, u), _pt(lv_pos, v))
        for k in range(3):
            e1[k] = (pv[k] - pu[k]) / luv
        e2[0] = (n[1] * e1[2] - n[2] * e1[1]) / ln
        e2[1] = (n[2] * e1[0] - n[0] * e1[2]) / ln
        e2[2] = (n[0] * e1[1] - n[1] * e1[0]) / ln
        quad = (u, c, v, a)
        for q in range(4):
            w = quad[q]
            px[q] = (lv_pos[w, 0] - pu[0]) * e1[0] + (lv_pos[w, 1] - pu[1]) * e1[1] + (lv_pos[w, 2] - pu[2]) * e1[2]
            py[q] = (lv_pos[w, 0] - pu[0]) * e2[0] + (lv_pos[w, 1] - pu[1]) * e2[1] + (lv_pos[w, 2] - pu[2]) * e2[2]
        for q in range(4):
            r = q + 1 if q < 3 else 0
            le[q] = np.sqrt((px[r] - px[q]) ** 2 + (py[r] - py[q]) ** 2)
        qual, ssx, ssy = _place_steiner(px, py, le, 4, sx, sy, tx, ty)
        if qual < _SIN_OK:
            continue
        xs = np.empty(3)
        for k in range(3):
            xs[k] = pu[k] + ssx * e1[k] + ssy * e2[k]
        ok = True
        for q in range(4):
            r = q + 1 if q < 3 else 0
            if _sin_min_angle(lv_pos[quad[q]], lv_pos[quad[r]], xs) < _SIN_OK:
                ok = False  # in 3D, with a just off the plane
                break
        if not ok:
            continue
        bs = np.empty(3)
        if not _barycentric(xs, r0, r1, r2, bs):
            continue
        bc = np.empty(3)
        for k in range(3):
            bc[k] = lf_bary[g, (jg + 2) % 3, k]
        sv = _new_vertex(lv_pos, lv_glob, cnt, xs)
        if sv < 0:
            return FULL_VERTICES
        for q in range(4):
            r = q + 1 if q < 3 else 0
            h = _new_face(lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt, g, quad[q], quad[r], sv)
            if h < 0:
                return FULL_FACES
            for j in range(2):
                w = quad[q] if j == 0 else quad[r]
                for k in range(3):
                    if w == u:
                        lf_bary[h, j, k] = bu[k]
                    elif w == v:
                        lf_bary[h, j, k] = bv[k]
                    elif w == c:
                        lf_bary[h, j, k] = bc[k]
                    else:
                        lf_bary[h, j, k] = ba[k]
            for k in range(3):
                lf_bary[h, 2, k] = bs[k]
        lf_alive[f] = False
        lf_alive[g] = False
        lf_changed[f] = True
        lf_changed[g] = True
        start = np.zeros(1, np.int64)
    return 0


@njit(cache=True, nogil=True)
def _vertex_faces(lf_v, lf_alive, nlv, nlf):
    """The alive faces at each local vertex, as (start (nlv + 1,), faces): faces[start[v]:start[v + 1]]."""
    start = np.zeros(nlv + 1, np.int64)
    for f in range(nlf):
        if lf_alive[f]:
            for i in range(3):
                start[lf_v[f, i] + 1] += 1
    for v in range(nlv):
        start[v + 1] += start[v]
    fill = start[:nlv].copy()
    faces = np.empty(start[nlv], np.int64)
    for f in range(nlf):
        if lf_alive[f]:
            for i in range(3):
                v = lf_v[f, i]
                faces[fill[v]] = f
                fill[v] += 1
    return start, faces


@njit(cache=True, nogil=True)
def _partner_at(lf_v, lf_alive, start, vf, u, v):
    """As _edge_partner, among the faces at u that :func:`_vertex_faces` listed (and are still alive)."""
    for r in range(start[u], start[u + 1]):
        h = vf[r]
        if lf_alive[h] and _edge_corner(lf_v, h, u, v) >= 0:
            return h
    return -1


@njit(cache=True, nogil=True)
def _all_faces_local(lv_pos, lv_glob, v, planes, boxes, nboxes, lo, hi, near):
    """Whether every face at local vertex v is in the local mesh: v is new, or it lies in the query box and
    within ``near`` of a box's slab (of a cut plane, for a width-0 tear), so that plan_step kept every face at
    it."""
    if lv_glob[v] < 0:
        return True
    if not _in_box(lv_pos, v, lo, hi):
        return False
    if nboxes == 0:
        for p in range(planes.shape[0]):
            sv = planes[p, 0] * lv_pos[v, 0] + planes[p, 1] * lv_pos[v, 1] + planes[p, 2] * lv_pos[v, 2] \
                - planes[p, 3]
            if abs(sv) <= near:
                return True
    for b in range(nboxes):
        sv = boxes[b, 0] * lv_pos[v, 0] + boxes[b, 1] * lv_pos[v, 1] + boxes[b, 2] * lv_pos[v, 2] - boxes[b, 3]
        if abs(sv) <= boxes[b, 4] + near:
            return True
    return False


@njit(cache=True, nogil=True)
def _in_box(vertex_pos, g, lo, hi):
    """Whether point g of ``vertex_pos`` lies in the box [lo, hi]."""
    for k in range(3):
        if vertex_pos[g, k] < lo[k] or vertex_pos[g, k] > hi[k]:
            return False
    return True


@njit(cache=True, nogil=True)
def _open_among(vertex_pos, face_vert, queried, lo, hi, ga, gb):
    """Whether the input edge {ga, gb} has at most one face: an end lies in the query box, so every face at it
    is among the ``queried`` faces (all that met the box, before plan_step kept those near the planes)."""
    if ga < 0 or gb < 0:
        return False
    if not (_in_box(vertex_pos, ga, lo, hi) or _in_box(vertex_pos, gb, lo, hi)):
        return False
    n = 0
    for r in range(queried.shape[0]):
        f = queried[r]
        a = face_vert[f, 0] == ga or face_vert[f, 1] == ga or face_vert[f, 2] == ga
        if a and (face_vert[f, 0] == gb or face_vert[f, 1] == gb or face_vert[f, 2] == gb):
            n += 1
    return n <= 1


@njit(cache=True, nogil=True)
def _none_beyond(vertex_pos, face_vert, queried, lv_pos, lv_glob, u, v, planes, boxes, nboxes, lo, hi, near):
    """Whether local edge {u, v}, with no local face across, has none at all: every face at one of its ends is
    local (:func:`_all_faces_local`: a face across would be one of them), or the input has no other face at
    that edge (:func:`_open_among`)."""
    return _all_faces_local(lv_pos, lv_glob, u, planes, boxes, nboxes, lo, hi, near) \
        or _all_faces_local(lv_pos, lv_glob, v, planes, boxes, nboxes, lo, hi, near) \
        or _open_among(vertex_pos, face_vert, queried, lo, hi, lv_glob[u], lv_glob[v])


@njit(cache=True, nogil=True)
def _remove_shreds(vertex_pos, face_vert, queried, lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt, gone, ngone,
                   planes, boxes, nboxes, lo, hi, near):
    """Remove every face the gap left with no neighbour. Where the tissue's surface lies within the plane snap
    of a box side, a face beside the boundary can be judged outside the gap while its neighbours are judged
    inside (now or by an earlier step); it would float in the hole. Such a shred goes with the gap.

    A shred is an alive face with a face of ``gone[:ngone]`` (the faces this gap removed) across one of its
    edges and no alive face across any: each of its other edges has a removed face across it, or none at all
    (:func:`_none_beyond`). Only faces with
    two corners at removed faces are looked at, and only faces at an edge's end are searched for its partner."""
    if ngone == 0:
        return
    nlf = cnt[1]
    touched = np.zeros(cnt[0], np.bool_)
    for r in range(ngone):
        for i in range(3):
            touched[lf_v[gone[r], i]] = True
    start, vf = _vertex_faces(lf_v, lf_alive, cnt[0], nlf)
    for f in range(nlf):
        if not lf_alive[f]:
            continue
        # an edge with a removed face across has both ends touched
        if int(touched[lf_v[f, 0]]) + int(touched[lf_v[f, 1]]) + int(touched[lf_v[f, 2]]) < 2:
            continue
        shred = True
        lost = False
        for j in range(3):
            u = lf_v[f, j]
            v = lf_v[f, (j + 1) % 3]
            if _partner_at(lf_v, lf_alive, start, vf, u, v) >= 0:
                shred = False
                break
            across = False
            if touched[u] and touched[v]:
                for r in range(ngone):
                    if _edge_corner(lf_v, gone[r], u, v) >= 0:
                        across = True
                        break
            if across:
                lost = True
            elif not _none_beyond(vertex_pos, face_vert, queried, lv_pos, lv_glob, u, v, planes, boxes, nboxes, lo,
                                  hi, near):
                shred = False
                break
        if shred and lost:
            lf_alive[f] = False
            lf_changed[f] = True


@njit(cache=True, nogil=True)
def _fans_at(lf_v, lf_alive, start, vf, x, fs, lab):
    """The fans of alive faces at local vertex x (faces joined across the edges at x they share): the faces go
    into ``fs``, each one's fan (0, 1, ...) into ``lab``. Returns (faces, fans)."""
    n = 0
    for r in range(start[x], start[x + 1]):
        g = vf[r]
        if lf_alive[g] and _corner_of(lf_v, g, x) >= 0:
            fs[n] = g
            lab[n] = -1
            n += 1
    nfan = 0
    for i in range(n):
        if lab[i] >= 0:
            continue
        lab[i] = nfan
        grew = True
        while grew:  # a fan has few faces: sweep until no face joins
            grew = False
            for j in range(n):
                if lab[j] != nfan:
                    continue
                for k in range(n):
                    if lab[k] < 0:
                        c, a, b = _opposite(lf_v, fs[j], x)
                        if _edge_corner(lf_v, fs[k], x, a) >= 0 or _edge_corner(lf_v, fs[k], b, x) >= 0:
                            lab[k] = nfan
                            grew = True
        nfan += 1
    return n, nfan


@njit(cache=True, nogil=True)
def _closed_fan(vertex_pos, face_vert, queried, cand, lv_glob, lf_v, lf_alive, start, vf, x, lo, hi):
    """Whether every edge at local vertex x, an existing vertex in the query box, has two faces: the local ones
    at x (:func:`_vertex_faces`' start, vf) and the ``queried`` faces at it that are not among the ``cand``
    copied into the local mesh. Vertices are told apart by their global number, or by their local one if new."""
    g = lv_glob[x]
    if g < 0 or not _in_box(vertex_pos, g, lo, hi):
        return False
    nb = np.empty(2 * (start[x + 1] - start[x] + queried.shape[0]), np.int64)
    n = 0
    for r in range(start[x], start[x + 1]):
        h = vf[r]
        c, a, b = _opposite(lf_v, h, x)
        if lf_alive[h] and c >= 0:
            nb[n] = lv_glob[a] if lv_glob[a] >= 0 else -(a + 1)
            nb[n + 1] = lv_glob[b] if lv_glob[b] >= 0 else -(b + 1)
            n += 2
    for r in range(queried.shape[0]):
        q = queried[r]
        c = -1
        for i in range(3):
            if face_vert[q, i] == g:
                c = i
        if c < 0:
            continue
        seen = False
        for k in range(cand.shape[0]):
            if cand[k] == q:
                seen = True
                break
        if not seen:
            nb[n] = face_vert[q, (c + 1) % 3]
            nb[n + 1] = face_vert[q, (c + 2) % 3]
            n += 2
    for i in range(n):
        k = 0
        for j in range(n):
            if nb[j] == nb[i]:
                k += 1
        if k != 2:
            return False
    return n > 0


@njit(cache=True, nogil=True)
def _has_local_neighbour(lf_v, lf_alive, start, vf, g):
    """Whether local face g shares an edge with an alive local face."""
    for j in range(3):
        if _partner_at(lf_v, lf_alive, start, vf, lf_v[g, j], lf_v[g, (j + 1) % 3]) >= 0:
            return True
    return False


@njit(cache=True, nogil=True)
def _loose(vertex_pos, face_vert, queried, lv_pos, lv_glob, lf_v, g, planes, boxes, nboxes, lo, hi, near):
    """Whether local face g, with no alive local face across any edge, has none at all (:func:`_none_beyond`)."""
    for j in range(3):
        if not _none_beyond(vertex_pos, face_vert, queried, lv_pos, lv_glob, lf_v[g, j], lf_v[g, (j + 1) % 3],
                            planes, boxes, nboxes, lo, hi, near):
            return False
    return True


@njit(cache=True, nogil=True)
def _shave_caps(vertex_pos, face_vert, queried, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt, planes,
                boxes, nboxes, lo, hi, near, reach, fresh_only, lip_v, lip_dir, nlip_box):
    """Beside a gap, remove every cap under 1 degree whose long edge lies on the tissue's boundary and whose
    apex lies within ``reach`` (a snap cap) of it: the gap takes the sliver, and the apex joins its edge. No flip
    can mend such a cap (nothing lies across its long edge) and no point inside it can. Where the apex also lies on a
    boundary (the gap's rim passing within a snap of an older hole's, or of the tissue's edge), taking the cap
    would leave two boundaries touching at it: the apex then gets one vertex per fan of faces left around it,
    at the same place, as a width-0 tear's lips do. An apex with faces the step does not see (an older vertex
    away from the gap) must have a closed fan (:func:`_closed_fan`): taking the cap opens it. A face across the
    cap's short edges must keep a neighbour, or have none at all once the cap goes: then it is a shred that hung
    by the cap (a strip between the gap and an older hole, narrower than a snap), and goes with it, as the ones
    :func:`_remove_shreds` finds do.

    A width-0 tear (``fresh_only``) shaves such caps too, but only a cap the step wrote whose apex is a point the
    step made: where its cut ends or runs within a snap cap of the tissue's boundary (an older lip, say), the cap
    between is one no flip or point mends, and taking it joins the apex to the boundary, as a snap onto that edge
    would. A vertex the fan split adds for a lip point (one of ``lip_v[:nlip_box[0]]``) is a lip point too, with
    the same direction; where the apex is no lip point (the cut's tip), the apex and its copies become lip points,
    each directed away from the side of the cut's plane that its fan does not lie on. Returns 0, or FULL_VERTICES
    when no vertex was left for a fan (the cap is kept then)."""
    start, vf = _vertex_faces(lf_v, lf_alive, cnt[0], cnt[1])
    fs = np.empty(0, np.int64)
    lab = np.empty(0, np.int64)
    shreds = np.empty(3, np.int64)
    for f in range(cnt[1]):
        if not lf_alive[f]:
            continue
        pa = _pt(lv_pos, lf_v[f, 0])
        pb = _pt(lv_pos, lf_v[f, 1])
        pc = _pt(lv_pos, lf_v[f, 2])
        if _sin_min_angle(pa, pb, pc) >= _SIN_1DEG:
            continue
        i = _widest_corner(lv_pos, lf_v, f)
        x = lf_v[f, i]
        u = lf_v[f, (i + 1) % 3]
        w = lf_v[f, (i + 2) % 3]
        if fresh_only and (lv_glob[x] >= 0 or not lf_changed[f]):
            continue
        d, t = _point_segment_dist(_pt(lv_pos, x), _pt(lv_pos, u), _pt(lv_pos, w))
        if d > reach or t <= 0.0 or t >= 1.0:
            continue
        if _partner_at(lf_v, lf_alive, start, vf, u, w) >= 0 or not _none_beyond(
                vertex_pos, face_vert, queried, lv_pos, lv_glob, u, w, planes, boxes, nboxes, lo, hi, near):
            continue
        local = _all_faces_local(lv_pos, lv_glob, x, planes, boxes, nboxes, lo, hi, near)
        if not local and not _closed_fan(vertex_pos, face_vert, queried, cand, lv_glob, lf_v, lf_alive, start, vf, x,
                                         lo, hi):
            continue
        m = start[x + 1] - start[x]
        if fs.shape[0] < m:
            fs = np.empty(2 * m, np.int64)
            lab = np.empty(2 * m, np.int64)
        lf_alive[f] = False
        afloat = False
        nshred = 0
        if local:
            for j in range(3):  # a face across the cap's short edges must keep a neighbour the step can see
                g = _partner_at(lf_v, lf_alive, start, vf, lf_v[f, j], lf_v[f, (j + 1) % 3])
                if g < 0 or _has_local_neighbour(lf_v, lf_alive, start, vf, g):
                    continue
                if _loose(vertex_pos, face_vert, queried, lv_pos, lv_glob, lf_v, g, planes, boxes, nboxes, lo, hi,
                          near):
                    lf_alive[g] = False  # or has none at all: a shred, which goes too
                    shreds[nshred] = g
                    nshred += 1
                else:
                    afloat = True
        n, nfan = _fans_at(lf_v, lf_alive, start, vf, x, fs, lab)
        if not local:
            # a closed fan opened: one fan, through faces the step does not see, and a face across a short edge
            # keeps the one across its other edge at x
            nfan = 1
        if (n == 0 and nshred == 0) or afloat or cnt[0] + nfan - 1 > lv_pos.shape[0]:
            # the apex or a face would be left alone, or no vertex is left for a fan
            lf_alive[f] = True
            for k in range(nshred):
                lf_alive[shreds[k]] = True
            if n > 0 and not afloat:
                return FULL_VERTICES
            continue
        lf_changed[f] = True
        for k in range(nshred):
            lf_changed[shreds[k]] = True
        lip = -1
        for k in range(nlip_box[0]):
            if lip_v[k] == x:
                lip = k
        # at width 0, the fans of an apex that is no lip point (the cut's tip, say) lie on the two sides of the
        # cut's plane through it: each copy is a lip point, away from the other side
        side = fresh_only and lip < 0 and nfan > 1 and planes.shape[0] > 0
        pl = 0
        if side:
            for p in range(1, planes.shape[0]):
                if abs(_dot(planes[p], lv_pos[x]) - planes[p, 3]) < abs(_dot(planes[pl], lv_pos[x]) - planes[pl, 3]):
                    pl = p
        for k in range(nfan):
            y = x
            if k > 0:
                y = _new_vertex(lv_pos, lv_glob, cnt, lv_pos[x])
                for j in range(n):
                    if lab[j] == k:
                        lf_v[fs[j], _corner_of(lf_v, fs[j], x)] = y
                        lf_changed[fs[j]] = True
            if nlip_box[0] >= lip_v.shape[0] or not (side or (lip >= 0 and k > 0)):
                continue
            sign = 1.0
            if side:  # the fan's side: where its faces' other corners lie, on the whole
                sd = 0.0
                for j in range(n):
                    if lab[j] == k:
                        for c in range(3):
                            sd += _dot(planes[pl], lv_pos[lf_v[fs[j], c]]) - planes[pl, 3]
                if sd == 0.0:
                    continue
                sign = 1.0 if sd > 0.0 else -1.0
            lip_v[nlip_box[0]] = y
            for m in range(3):
                lip_dir[nlip_box[0], m] = sign * planes[pl, m] if side else lip_dir[lip, m]
            nlip_box[0] += 1
        if nfan > 1:  # the faces at x changed
            start, vf = _vertex_faces(lf_v, lf_alive, cnt[0], cnt[1])
    return 0


@njit(cache=True, nogil=True)
def _on_slab_side(lv_pos, lf_v, f, box, tol):
    """Whether all three corners of face f lie within ``tol`` of the same side of the slab ``box`` (n, d, half
    width)."""
    side = 0.0
    for i in range(3):
        v = lf_v[f, i]
        sv = box[0] * lv_pos[v, 0] + box[1] * lv_pos[v, 1] + box[2] * lv_pos[v, 2] - box[3]
        if abs(abs(sv) - box[4]) >= tol:
            return False
        if i == 0:
            side = sv
        elif sv * side < 0.0:
            return False
    return True


@njit(cache=True, nogil=True)
def _keep_faces_attached(lv_pos, lv_glob, lf_v, lf_alive, cnt, cut, ncut_box, planes, boxes, lo, hi, near):
    """A straight cut frees no face: a face that it would cut on every side with a face across (the others are
    the tissue's boundary, an earlier tear along the same line, say) is one whose corners all snapped onto
    the cut, which then ran along its edges: a face lying in the plane, or one beside an old tear. It would come
    off as a fragment the blade never freed. It stays on the side of the face across its longest cut edge: that
    edge is taken off the cut."""
    nlf = cnt[1]
    on_cut = np.zeros(cnt[0], np.bool_)
    for k in range(ncut_box[0]):
        on_cut[cut[k, 0]] = True
        on_cut[cut[k, 1]] = True
    start = np.zeros(1, np.int64)
    vf = np.zeros(0, np.int64)
    for f in range(nlf):
        if not lf_alive[f] or int(on_cut[lf_v[f, 0]]) + int(on_cut[lf_v[f, 1]]) + int(on_cut[lf_v[f, 2]]) < 2:
            continue
        ncut = ncut_box[0]
        j = -1
        best = -1.0
        free = True
        for i in range(3):
            a = lf_v[f, i]
            b = lf_v[f, (i + 1) % 3]
            if _is_cut(cut, ncut, a, b):
                d = _dist(_pt(lv_pos, a), _pt(lv_pos, b))
                if d > best:
                    best = d
                    j = i
            else:
                if start.shape[0] == 1:
                    start, vf = _vertex_faces(lf_v, lf_alive, cnt[0], nlf)
                if _partner_at(lf_v, lf_alive, start, vf, a, b) >= 0 or not (
                        _all_faces_local(lv_pos, lv_glob, a, planes, boxes, 0, lo, hi, near)
                        and _all_faces_local(lv_pos, lv_glob, b, planes, boxes, 0, lo, hi, near)):
                    free = False  # attached across this edge (or it may be: a face there is not local)
                    break
        if not free or j < 0:
            continue
        a = lf_v[f, j]
        b = lf_v[f, (j + 1) % 3]
        for k in range(ncut):
            if (cut[k, 0] == a and cut[k, 1] == b) or (cut[k, 0] == b and cut[k, 1] == a):
                for c in range(3):
                    cut[k, c] = cut[ncut - 1, c]
                ncut_box[0] = ncut - 1
                break


@njit(cache=True, nogil=True)
def _holds_new(lf_v, lf_bary, lv_glob, f):
    """Whether face f's root holds each of its corners that the step made."""
    for c in range(3):
        if lv_glob[lf_v[f, c]] < 0 and _outside(lf_bary[f, c]) > _BARY_IN:
            return False
    return True


@njit(cache=True, nogil=True)
def _homes_first(lf_v, lf_bary, lv_glob, fs, n, nlv):
    """Order the faces to write, ``fs[:n]``, so that each vertex the step made is first written in a face whose
    root it lies inside: a new vertex's attributes, skin influences and particles come from its first written
    corner (see :class:`TissueMesh`), and extrapolated coordinates would give it negative weights. A pass may
    leave a vertex outside the root of a face it writes first (a cap flipped across a root edge, a point moved
    onto an edge of another root). A face is ready when each of its new vertices lies inside its root or was
    written before; the first face left that is ready is written next, or the first face left when none is (a
    vertex outside every root it is written in). Nearly every step keeps its order."""
    late = False
    for i in range(n):
        if not _holds_new(lf_v, lf_bary, lv_glob, fs[i]):
            late = True
            break
    if not late:
        return
    written = np.zeros(nlv, np.bool_)
    done = np.zeros(n, np.bool_)
    order = np.empty(n, np.int64)
    for k in range(n):
        pick = -1
        for i in range(n):
            if done[i]:
                continue
            if pick < 0:
                pick = i  # the first face left, if none is ready
            f = fs[i]
            ready = True
            for c in range(3):
                x = lf_v[f, c]
                if lv_glob[x] < 0 and not written[x] and _outside(lf_bary[f, c]) > _BARY_IN:
                    ready = False
            if ready:
                pick = i
                break
        done[pick] = True
        order[k] = fs[pick]
        for c in range(3):
            written[lf_v[fs[pick], c]] = True
    for i in range(n):
        fs[i] = order[i]


@njit(cache=True, nogil=True)
def plan_step(vertex_pos, face_vert, cand, planes, cons, ncons, boxes, box_cons, nbox_cons, nboxes, lo, hi,
              snap_base, snap_rel, snap_cap, snap_plane, vmap, face_origin, first_new, bary_out,
              out_vpos, out_fvert, out_froot, out_fbary, out_removed, out_lip_v, out_lip_dir, counts):
    """Plan one tear step on the candidate faces ``cand`` (alive face slots).

    Args:
        vertex_pos: float64 (V, 3) vertex positions.
        face_vert: int32 (F, 3) face corners.
        cand: int32 (C,) candidate face slots.
        planes: float64 (P, 4) cut planes (n, d).
        cons: float64 (P, K, 4) half-spaces bounding each piece; ncons: int64 (P,) how many are used.
        boxes: float64 (B, 5) slab of each removal box (n, d, half width); box_cons, nbox_cons: as cons.
        nboxes: number of removal boxes (0 for a width-0 tear, which splits vertices along the cut).
        lo, hi: float64 (3,) the box the candidates were queried with: every alive face that meets it is in
            ``cand``.
        vmap: int32 (V,) scratch, all -1 on entry and on return.
        face_origin: int32 (F,) the input face each face slot was cut from (see :func:`_drop_straight_points`).
        first_new: vertex slots from here on were made by tears; those under it are never dropped.
        bary_out: how far outside its root (in barycentric coordinates) a corner of a face written where a point
            is dropped may lie (:data:`BARY_OUT_RENORMALISED` for a tissue with normals or skin weights).
        out_*: output buffers, sized by the caller for this step (the local mesh is sized like them, so
            oversized buffers cost time). New vertices are referred to as -(k + 1) in ``out_fvert``.
        counts: int64 (N_COUNTS,) filled with the counts and the status.

    Face slots in ``out_removed`` are the candidates that no longer exist as they were; ``out_fvert`` rows are
    the faces to write (new ones and rewired ones), each with the input face it came from in ``out_froot`` and
    its corners' barycentric coordinates with respect to that face in ``out_fbary``.
    """
    for k in range(N_COUNTS):
        counts[k] = 0
    # Keep only the candidates a piece's plane passes through (or near: snapping reaches 2 snap caps) or, for
    # a destructive tear, those inside a box's slab (every piece of which lies in a box's slab). Everything the
    # step can change is among them: the faces around any vertex on a cut have that vertex near the plane.
    near = 2.0 * snap_cap + snap_plane
    keep = np.empty(cand.shape[0], np.int64)
    nk = 0
    for ci in range(cand.shape[0]):
        f = cand[ci]
        hit = False
        if nboxes == 0:
            for p in range(planes.shape[0]):
                smin, smax = _face_plane_range(vertex_pos, face_vert, f, planes[p])
                if smin <= near and smax >= -near:
                    hit = True
                    break
        else:
            for b in range(nboxes):
                smin, smax = _face_plane_range(vertex_pos, face_vert, f, boxes[b])
                if smin <= boxes[b, 4] + near and smax >= -boxes[b, 4] - near:
                    hit = True
                    break
        if hit:
            keep[nk] = f
            nk += 1
    queried = cand
    cand = keep[:nk]
    nc = cand.shape[0]
    lvc = 3 * nc + out_vpos.shape[0]
    lfc = out_fvert.shape[0]
    lv_pos = np.empty((lvc, 3))
    lv_glob = np.empty(lvc, np.int64)
    lf_v = np.empty((lfc, 3), np.int64)
    lf_alive = np.zeros(lfc, np.bool_)
    lf_root = np.empty(lfc, np.int64)
    lf_tag = np.empty(lfc, np.int64)
    lf_bary = np.empty((lfc, 3, 3))  # rows are written whole when a face is made
    lf_changed = np.zeros(lfc, np.bool_)
    cnt = np.zeros(2, np.int64)
    if nc > lfc:
        counts[STATUS] = FULL_FACES
        return
    # Copy the candidates into the local mesh.
    for ci in range(nc):
        f = cand[ci]
        for i in range(3):
            g = face_vert[f, i]
            lv = vmap[g]
            if lv < 0:
                lv = cnt[0]
                cnt[0] += 1
                vmap[g] = lv
                lv_glob[lv] = g
                for k in range(3):
                    lv_pos[lv, k] = vertex_pos[g, k]
            lf_v[ci, i] = lv
            for k in range(3):
                lf_bary[ci, i, k] = 1.0 if k == i else 0.0
        lf_alive[ci] = True
        lf_root[ci] = ci
        lf_changed[ci] = False
    cnt[1] = nc
    for lv in range(cnt[0]):
        vmap[lv_glob[lv]] = -1

    cut = np.empty((4 * lfc, 3), np.int64)
    ncut_box = np.zeros(1, np.int64)
    s = np.empty(lvc)
    defects = 0
    for p in range(planes.shape[0]):
        r = _apply_piece(lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag, lf_bary, lf_changed, cnt,
                         planes[p], cons[p], ncons[p], snap_base, snap_rel, snap_cap, snap_plane,
                         cut, p, ncut_box, s)
        if r < 0:
            counts[STATUS] = r
            return
        defects += r

    if nboxes == 0:
        _keep_faces_attached(lv_pos, lv_glob, lf_v, lf_alive, cnt, cut, ncut_box, planes, boxes, lo, hi, near)
    _improve_angles(lv_pos, lf_v, lf_alive, lf_root, lf_bary, lf_changed, cnt, cut, ncut_box[0], 4)
    nlip_box = np.zeros(1, np.int64)
    if nboxes == 0:
        # Steiner points before the split: the cavities then see one vertex per cut vertex
        r = _mend(vertex_pos, face_vert, cand, face_origin, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag,
                  lf_bary, lf_changed, cnt, cut, ncut_box, snap_base, snap_rel, snap_cap, snap_plane, _SIN_FIX, planes,
                  planes, boxes, nboxes, lo, hi, near, bary_out)
        if r < 0:
            counts[STATUS] = r
            return
        r = _split_fans(lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt, cut, ncut_box[0], planes,
                        out_lip_v, out_lip_dir, nlip_box)
        if r < 0:
            counts[STATUS] = r
            return
        r = _shave_caps(vertex_pos, face_vert, queried, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt,
                        planes, boxes, nboxes, lo, hi, near, snap_cap, True, out_lip_v, out_lip_dir, nlip_box)
        if r < 0:
            counts[STATUS] = r
            return
    else:
        cen = np.empty(3)
        gone = np.empty(cnt[1], np.int64)  # the faces the gap removes
        ngone = 0
        for f in range(cnt[1]):
            if not lf_alive[f]:
                continue
            for k in range(3):
                cen[k] = (lv_pos[lf_v[f, 0], k] + lv_pos[lf_v[f, 1], k] + lv_pos[lf_v[f, 2], k]) / 3.0
            for b in range(nboxes):
                sb = boxes[b, 0] * cen[0] + boxes[b, 1] * cen[1] + boxes[b, 2] * cen[2] - boxes[b, 3]
                # a face lying in one of the box's faces (the tissue's surface there, within the plane snap) is
                # inside: by the centroid alone, rounding would keep some such faces and drop their neighbours,
                # leaving them afloat
                lim = boxes[b, 4]
                if abs(sb) >= lim and _on_slab_side(lv_pos, lf_v, f, boxes[b], snap_plane):
                    lim += snap_plane
                # a centroid exactly on the shared cap of two boxes belongs to both (nothing rounds it out)
                if abs(sb) < lim and _box_violation(lv_pos, lf_v, f, cen, box_cons[b], nbox_cons[b], snap_plane) \
                        < 1e-3 * snap_base:
                    lf_alive[f] = False
                    lf_changed[f] = True
                    gone[ngone] = f
                    ngone += 1
                    break
        _remove_shreds(vertex_pos, face_vert, queried, lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt, gone, ngone,
                       planes, boxes, nboxes, lo, hi, near)
        # Steiner points after the removal (cavities are made of faces that stay), and only under 1 degree:
        # points beside the gap lie next to the planes the next step cuts along. Caps under 3 degrees are split
        # too: a face the step leaves at a few degrees beside the gap is cut by the next box's sides or cap
        # into a needle that only rungs can mend, and not always. Cap points keep away from the slab's two
        # sides, which the next step cuts along.
        r = _mend(vertex_pos, face_vert, cand, face_origin, lv_pos, lv_glob, lf_v, lf_alive, lf_root, lf_tag,
                  lf_bary, lf_changed, cnt, cut, ncut_box, snap_base, snap_rel, snap_cap, snap_plane, _SIN_1DEG,
                  planes[:2], planes, boxes, nboxes, lo, hi, near, bary_out)
        if r < 0:
            counts[STATUS] = r
            return
        r = _shave_caps(vertex_pos, face_vert, queried, cand, lv_pos, lv_glob, lf_v, lf_alive, lf_changed, cnt,
                        planes, boxes, nboxes, lo, hi, near, snap_cap, False, out_lip_v, out_lip_dir, nlip_box)
        if r < 0:
            counts[STATUS] = r
            return

    _drop_straight_points(vertex_pos, face_vert, cand, face_origin, first_new, lv_pos, lv_glob, lf_v, lf_alive,
                          lf_root, lf_tag, lf_bary, lf_changed, cnt, cut, ncut_box[0], planes, boxes, nboxes, lo,
                          hi, near, snap_cap, 0.1 * snap_base, bary_out)

    # Emit. New local vertices get output numbers in creation order; only referenced ones are kept.
    nlv = cnt[0]
    used = np.zeros(nlv, np.bool_)
    _mark_corners(lf_v, lf_alive, cnt[1], used)
    out_id = np.full(nlv, -1, np.int64)
    nnew = 0
    for v in range(nlv):
        if lv_glob[v] >= 0:
            out_id[v] = lv_glob[v]
        elif used[v]:
            if nnew >= out_vpos.shape[0]:
                counts[STATUS] = FULL_VERTICES
                return
            for k in range(3):
                out_vpos[nnew, k] = lv_pos[v, k]
            out_id[v] = -(nnew + 1)
            nnew += 1
    nrem = 0
    for ci in range(nc):
        if lf_changed[ci] or not lf_alive[ci]:
            out_removed[nrem] = cand[ci]
            nrem += 1
    written = np.empty(cnt[1], np.int64)
    nw = 0
    for f in range(cnt[1]):
        if lf_alive[f] and lf_changed[f]:
            written[nw] = f
            nw += 1
    _homes_first(lf_v, lf_bary, lv_glob, written, nw, nlv)
    nout = 0
    for w in range(nw):
        f = written[w]
        for i in range(3):
            out_fvert[nout, i] = out_id[lf_v[f, i]]
            for k in range(3):
                out_fbary[nout, i, k] = lf_bary[f, i, k]
        out_froot[nout] = cand[lf_root[f]]
        nout += 1
    nlip = 0
    for k in range(nlip_box[0]):  # a lip point dropped since (see _drop_straight_points) is no lip
        if used[out_lip_v[k]]:
            out_lip_v[nlip] = out_id[out_lip_v[k]]
            for m in range(3):
                out_lip_dir[nlip, m] = out_lip_dir[k, m]
            nlip += 1
    counts[N_NEW_VERTICES] = nnew
    counts[N_FACES_OUT] = nout
    counts[N_REMOVED] = nrem
    counts[N_LIPS] = nlip
    counts[N_DEFECTS] = defects
    counts[STATUS] = OK
