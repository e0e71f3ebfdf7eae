"""From scalpel poses to the cut pieces of one tear step.

A blade sample is the cutting edge at one instant: tip ``p`` and end ``p + R(q) (0, L, 0)``. Two consecutive
samples sweep the quad tip0, end0, end1, tip1. Its plane contains the first blade exactly (so a stroke torn
in many steps continues from where the previous step stopped) and is spanned by the blade and the mean motion
of its two ends; the second blade is projected onto it. The region of the cut is the convex hull of the four
corners in that plane.

A destructive tear of width w cuts the boundary of a box instead: the slab ``|n . x - d| <= w/2`` between the
blade's start and end positions and between the paths of its tip and end. Consecutive boxes of one stroke
meet on a mitre plane (the bisector of the previous box's end cap and this box's start), so the tear's edge
has neither overlaps nor wedges where the path turns; the previous box's part beyond its provisional end cap
up to the mitre is removed with this step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

MAX_CONSTRAINTS = 6
#: two slab sides, end cap, start cap or the mitre wedge's two sides, and the tip and end sides of each box
MAX_PIECES = 9


def quat_rotate(q, v) -> tuple[float, float, float]:
    """Rotate v by the unit quaternion q = (x, y, z, w): v + 2w (u x v) + 2 u x (u x v), with u = (x, y, z).

    Plain float arithmetic: on 3-vectors numpy's call overhead would cost more than the math. The obvious form
    that :func:`blade_segment`'s written-out column is tested against."""
    x, y, z, w = map(float, q)
    vx, vy, vz = map(float, v)
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def blade_segment(p, q, blade_length: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip and end of the blade for pose (p, q): the end is p + R(q) (0, blade_length, 0).

    q need not be unit length; it is normalised here (a zero quaternion is rejected at the edges)."""
    qx, qy, qz, qw = map(float, q)
    scale = max(abs(qx), abs(qy), abs(qz), abs(qw))
    qx, qy, qz, qw = qx / scale, qy / scale, qz / scale, qw / scale
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    x, y, z, w = qx / n, qy / n, qz / n, qw / n
    # R(q) (0, L, 0), written out: the second column of the rotation matrix, times L
    r0 = 2.0 * (x * y - w * z) * blade_length
    r1 = (1.0 - 2.0 * (x * x + z * z)) * blade_length
    r2 = 2.0 * (y * z + w * x) * blade_length
    px, py, pz = map(float, p)
    return np.array((px, py, pz)), np.array((px + r0, py + r1, pz + r2))


@njit(cache=True, nogil=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True, nogil=True)
def _norm(v):
    return np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@njit(cache=True, nogil=True)
def _unit(v):
    n = _norm(v)
    return v / n if n > 0 else v.copy()


@njit(cache=True, nogil=True)
def _set_halfspace(out, c, point):
    """out = half-space c . x <= c . point (c unit)."""
    out[0] = c[0]
    out[1] = c[1]
    out[2] = c[2]
    out[3] = c[0] * point[0] + c[1] * point[1] + c[2] * point[2]


@njit(cache=True, nogil=True)
def _set_line_constraint(out, n, a, b, inside):
    """Half-space bounded by the plane through line ab containing the normal n, with ``inside`` inside."""
    c = _unit(_cross(n, b - a))
    if np.dot(c, inside - a) > 0:
        c = -c
    _set_halfspace(out, c, a)


@njit(cache=True, nogil=True)
def _set_plane(out, n, d):
    out[0] = n[0]
    out[1] = n[1]
    out[2] = n[2]
    out[3] = d


@njit(cache=True, nogil=True)
def _hull4(px, py):
    """Convex hull (counter-clockwise indices, count) of 4 points in 2-D, by the monotone chain."""
    order = np.empty(4, np.int64)
    idx = np.arange(4)
    # sort by (x, y)
    for i in range(4):
        order[i] = idx[i]
    for i in range(1, 4):
        j = i
        while j > 0 and (px[order[j]] < px[order[j - 1]] or
                         (px[order[j]] == px[order[j - 1]] and py[order[j]] < py[order[j - 1]])):
            tmp = order[j]
            order[j] = order[j - 1]
            order[j - 1] = tmp
            j -= 1
    hull = np.empty(8, np.int64)
    k = 0
    for i in range(4):
        o = order[i]
        while k >= 2 and ((px[hull[k - 1]] - px[hull[k - 2]]) * (py[o] - py[hull[k - 2]]) -
                          (py[hull[k - 1]] - py[hull[k - 2]]) * (px[o] - px[hull[k - 2]])) <= 0:
            k -= 1
        hull[k] = o
        k += 1
    lower = k + 1
    for i in range(2, -1, -1):
        o = order[i]
        while k >= lower and ((px[hull[k - 1]] - px[hull[k - 2]]) * (py[o] - py[hull[k - 2]]) -
                              (py[hull[k - 1]] - py[hull[k - 2]]) * (px[o] - px[hull[k - 2]])) <= 0:
            k -= 1
        hull[k] = o
        k += 1
    return hull, k - 1


@njit(cache=True, nogil=True)
def pieces_kernel(tip0, end0, tip1, end1, width, has_prev, prev_plane, prev_tip_con, prev_end_con,
                  prev_cap_con, prev_corners, motion_tol, margin,
                  planes, cons, ncons, boxes, box_cons, nbox_cons, lo, hi, normal, motion,
                  next_plane, next_tip_con, next_end_con, next_cap_con, next_corners):
    """Fill the cut pieces of one step. Returns (pieces, boxes), or (0, 0) when the blade swept nothing."""
    b0 = end0 - tip0
    move = (tip1 - tip0) + (end1 - end0)
    if max(_norm(tip1 - tip0), _norm(end1 - end0)) <= motion_tol:
        return 0, 0
    nvec = _cross(b0, move)
    if _norm(nvec) <= 1e-12 * _norm(b0) * _norm(move) or _norm(nvec) == 0.0:
        return 0, 0  # the blade slid along itself: it sweeps no area
    n = _unit(nvec)
    d = np.dot(n, tip0)
    tip1p = tip1 - (np.dot(n, tip1) - d) * n
    end1p = end1 - (np.dot(n, end1) - d) * n
    corners = np.empty((4, 3))
    corners[0] = tip0
    corners[1] = end0
    corners[2] = end1p
    corners[3] = tip1p
    for k in range(3):
        normal[k] = n[k]
        motion[k] = 0.5 * move[k]

    if width <= 0.0:
        e1 = _unit(b0)
        e2 = _cross(n, e1)
        px = np.empty(4)
        py = np.empty(4)
        for i in range(4):
            px[i] = np.dot(corners[i] - tip0, e1)
            py[i] = np.dot(corners[i] - tip0, e2)
        hull, nh = _hull4(px, py)
        if nh < 3:
            return 0, 0
        centre = np.zeros(3)
        for i in range(nh):
            centre += corners[hull[i]] / nh
        _set_plane(planes[0], n, d)
        for i in range(nh):
            _set_line_constraint(cons[0, i], n, corners[hull[i]], corners[hull[(i + 1) % nh]], centre)
        ncons[0] = nh
        for k in range(3):
            lo[k] = corners[:, k].min() - margin
            hi[k] = corners[:, k].max() + margin
        return 1, 0

    hw = 0.5 * width
    tip_con = np.empty(4)
    end_con = np.empty(4)
    cap_con = np.empty(4)
    start_con = np.empty(4)
    _set_line_constraint(tip_con, n, tip0, tip1p, end0)
    _set_line_constraint(end_con, n, end0, end1p, tip0)
    c_end = _unit(_cross(n, end1p - tip1p))
    if np.dot(c_end, move) < 0:
        c_end = -c_end
    _set_halfspace(cap_con, c_end, tip1p)
    c_start = _unit(_cross(n, b0))
    if np.dot(c_start, move) < 0:
        c_start = -c_start
    mitre = has_prev and np.dot(prev_cap_con[:3], c_start) > 0.0
    c_m = _unit(prev_cap_con[:3] + c_start)
    if mitre:
        _set_halfspace(start_con, -c_m, tip0)
    else:
        _set_halfspace(start_con, -c_start, tip0)
    slab_hi = np.empty(4)
    slab_lo = np.empty(4)
    _set_halfspace(slab_hi, n, tip0 + hw * n)
    _set_halfspace(slab_lo, -n, tip0 - hw * n)
    box = (tip_con, end_con, cap_con, start_con)
    caps = (slab_hi, slab_lo, tip_con, end_con)
    _set_plane(planes[0], n, d + hw)
    _set_plane(planes[1], n, d - hw)
    _set_plane(planes[2], c_end, cap_con[3])
    for i in range(4):
        cons[0, i] = box[i]
        cons[1, i] = box[i]
        cons[2, i] = caps[i]
    ncons[0] = ncons[1] = ncons[2] = 4
    boxes[0, :3] = n
    boxes[0, 3] = d
    boxes[0, 4] = hw
    for i in range(4):
        box_cons[0, i] = box[i]
    nbox_cons[0] = 4
    npieces = 3
    nboxes = 1
    for k in range(3):
        lo[k] = corners[:, k].min() - hw - margin
        hi[k] = corners[:, k].max() + hw + margin
    pn = prev_plane[:3]
    mit = np.empty(4)
    if mitre:
        _set_halfspace(mit, c_m, tip0)
        wedge = (prev_tip_con, prev_end_con, -prev_cap_con, mit)
        _set_plane(planes[3], pn, prev_plane[3] + hw)
        _set_plane(planes[4], pn, prev_plane[3] - hw)
        for i in range(4):
            cons[3, i] = wedge[i]
            cons[4, i] = wedge[i]
            box_cons[1, i] = wedge[i]
        ncons[3] = ncons[4] = 4
        boxes[1, :3] = pn
        boxes[1, 3] = prev_plane[3]
        boxes[1, 4] = hw
        nbox_cons[1] = 4
        npieces = 5
        nboxes = 2
        for k in range(3):
            lo[k] = min(lo[k], min(prev_corners[0, k], prev_corners[1, k]) - hw - margin)
            hi[k] = max(hi[k], max(prev_corners[0, k], prev_corners[1, k]) + hw + margin)
    else:
        _set_plane(planes[3], -c_start, start_con[3])
        for i in range(4):
            cons[3, i] = caps[i]
        ncons[3] = 4
        npieces = 4
    # The box's sides along the tip's and the end's paths: where the blade's tip (or end) runs inside the
    # tissue's surface, faces across them are clipped there too, not kept or dropped whole by their centroid.
    npieces = _side_pieces(planes, cons, ncons, npieces, tip_con, end_con, slab_hi, slab_lo, cap_con, start_con)
    if mitre:
        wedge_hi = np.empty(4)
        wedge_lo = np.empty(4)
        _set_halfspace(wedge_hi, pn, pn * (prev_plane[3] + hw))
        _set_halfspace(wedge_lo, -pn, pn * (prev_plane[3] - hw))
        npieces = _side_pieces(planes, cons, ncons, npieces, prev_tip_con, prev_end_con, wedge_hi, wedge_lo,
                               -prev_cap_con, mit)
    _set_plane(next_plane, n, d)
    next_tip_con[:] = tip_con
    next_end_con[:] = end_con
    next_cap_con[:] = cap_con
    next_corners[0] = tip1p
    next_corners[1] = end1p
    return npieces, nboxes


@njit(cache=True, nogil=True)
def _side_pieces(planes, cons, ncons, k, tip_con, end_con, hi, lo, cap, start):
    """Add the pieces on a box's tip and end sides (the planes of ``tip_con`` and ``end_con``), each bounded by
    the box's slab (``hi``, ``lo``) and its two ends (``cap``, ``start``). Returns the new piece count."""
    for side in (tip_con, end_con):
        _set_plane(planes[k], side[:3], side[3])
        cons[k, 0] = hi
        cons[k, 1] = lo
        cons[k, 2] = cap
        cons[k, 3] = start
        ncons[k] = 4
        k += 1
    return k


@dataclass(frozen=True)
class BoxEnd:
    """What the next box of a destructive stroke needs from the previous one to meet it on a mitre."""

    plane: np.ndarray  # (4,) n, d of the previous slab
    tip_con: np.ndarray  # (4,) half-spaces of the previous box
    end_con: np.ndarray
    cap_con: np.ndarray  # previous end cap: c . x <= e
    corners: np.ndarray  # (2, 3) previous blade end position (tip, end), projected


@dataclass
class StepPieces:
    planes: np.ndarray  # (P, 4)
    cons: np.ndarray  # (P, MAX_CONSTRAINTS, 4)
    ncons: np.ndarray  # (P,) int64
    boxes: np.ndarray  # (B, 5)
    box_cons: np.ndarray  # (B, MAX_CONSTRAINTS, 4)
    nbox_cons: np.ndarray  # (B,)
    lo: np.ndarray  # (3,) query box
    hi: np.ndarray
    box_end: BoxEnd | None
    normal: np.ndarray  # (3,) normal of the swept plane
    motion: np.ndarray  # (3,) mean motion of the blade over the step


#: stands in for a box end a step has no use for: the previous one of a stroke's first box (pieces_kernel reads
#: it only with has_prev) and the next one at width 0 (written only for a width > 0)
NO_PREV = BoxEnd(np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4), np.zeros((2, 3)))


class PieceBuffers:
    """Preallocated outputs of :func:`pieces_kernel`, reused from step to step."""

    def __init__(self):
        self.planes = np.zeros((MAX_PIECES, 4))
        self.cons = np.zeros((MAX_PIECES, MAX_CONSTRAINTS, 4))
        self.ncons = np.zeros(MAX_PIECES, np.int64)
        self.boxes = np.zeros((2, 5))
        self.box_cons = np.zeros((2, MAX_CONSTRAINTS, 4))
        self.nbox_cons = np.zeros(2, np.int64)
        self.lo, self.hi, self.normal, self.motion = np.empty(3), np.empty(3), np.empty(3), np.empty(3)

    def used(self, npieces: int, nboxes: int) -> tuple:
        """Views of the rows in use: planes, cons, ncons, boxes, box_cons, nbox_cons."""
        return (self.planes[:npieces], self.cons[:npieces], self.ncons[:npieces], self.boxes[:nboxes],
                self.box_cons[:nboxes], self.nbox_cons[:nboxes])


def new_box_end() -> BoxEnd:
    """Room for what :func:`step_pieces` passes from one box to the next."""
    return BoxEnd(np.empty(4), np.empty(4), np.empty(4), np.empty(4), np.empty((2, 3)))


def step_pieces(tip0, end0, tip1, end1, width: float, prev: BoxEnd | None, motion_tol: float,
                margin: float, buffers: PieceBuffers | None = None, box_end: BoxEnd | None = None
                ) -> StepPieces | None:
    """Cut pieces of the step between two active blade samples; None when the blade swept nothing.

    The returned arrays are views into ``buffers`` (fresh ones if not given): valid until the next call. For a
    width > 0, the box's end goes to ``box_end`` (fresh if not given), which must not be ``prev``."""
    b = buffers or PieceBuffers()
    nxt = (box_end or new_box_end()) if width > 0 else NO_PREV
    p = prev or NO_PREV
    npieces, nboxes = pieces_kernel(
        tip0, end0, tip1, end1, float(width), prev is not None, p.plane, p.tip_con, p.end_con, p.cap_con,
        p.corners, motion_tol, margin, b.planes, b.cons, b.ncons, b.boxes, b.box_cons, b.nbox_cons, b.lo, b.hi,
        b.normal, b.motion, nxt.plane, nxt.tip_con, nxt.end_con, nxt.cap_con, nxt.corners)
    if npieces == 0:
        return None
    return StepPieces(*b.used(npieces, nboxes), b.lo, b.hi, nxt if width > 0 else None, b.normal, b.motion)
