"""The planning half of a tear step in one compiled call: the blade's cut pieces, the grid query, the plan.

Each part is its own kernel, tested on its own (:func:`~.blade.pieces_kernel`, :func:`~.grid.grid_query`,
:func:`~.kernels.plan_step`); :func:`plan_tear` only chains them. A kernel call costs a fixed price per argument
(about 0.2 us on a slow core) and every Python line between the calls costs about as much, so three calls with
their glue cost about 40 us a step more than one.

It changes nothing but its outputs and scratch, so the caller may call it again, with larger buffers, whenever
it reports that one was too small.

numba's cache holds the code of what a kernel calls with the kernel, but checks only the kernel's own file for
changes; this file therefore drops its cache when one of the files it calls into is newer (see
:func:`flush_if_stale`), or an edit to them would go unseen.
"""

from __future__ import annotations

import os

import numpy as np
from numba import njit

from . import blade, grid, kernels
from .blade import pieces_kernel
from .grid import grid_query
from .kernels import _SIN_1DEG, N_COUNTS, N_FACES_OUT, N_REMOVED, OK, STATUS, _sin_min_angle, plan_step

# info[PLAN_STATUS] after plan_tear
PLANNED = 0  # ``counts`` holds the plan (its own status says whether the output buffers were big enough)
NO_SWEEP = 1  # the blade swept nothing (it did not move, or slid along itself): nothing else was done
CAND_FULL = 2  # more candidate faces than ``cand`` holds
OUT_FULL = 3  # the output buffers hold fewer than ``info[PLAN_NEED]`` rows
PLAN_STATUS = 0
PLAN_CANDIDATES = 1  # candidate faces found
PLAN_NEED = 2  # the output rows the plan was (or would have been) given
PLAN_PIECES = 3
PLAN_BOXES = 4
PLAN_SLIVERS = 5  # faces under 1 degree the plan writes, less those it removes (see plan_slivers)
PLAN_NEW_SLIVERS = 6  # faces under 1 degree the plan writes in a root that is none (see plan_slivers)
N_INFO = 7

#: the fewest output rows a plan is given (a power of two); it gets the smallest power of two that is at
#: least OUT_PER_CANDIDATE rows per candidate face plus OUT_MIN
OUT_MIN = 64
OUT_PER_CANDIDATE = 8


@njit(cache=True, nogil=True)
def plan_need(ncand, need_min):
    """Output rows for a plan over ``ncand`` candidates: a power of two (the plan sizes its local mesh like its
    buffers, so oversized ones cost time), at least ``need_min``."""
    need = OUT_MIN
    while need < OUT_PER_CANDIDATE * ncand + OUT_MIN or need < need_min:
        need *= 2
    return need


@njit(cache=True, nogil=True)
def _is_sliver(vertex_pos, face_vert, f):
    """Whether face slot f of the mesh has an angle under 1 degree."""
    return _sin_min_angle(vertex_pos[face_vert[f, 0]], vertex_pos[face_vert[f, 1]],
                          vertex_pos[face_vert[f, 2]]) < _SIN_1DEG


@njit(cache=True, nogil=True)
def plan_slivers(vertex_pos, face_vert, out_vpos, out_fvert, out_froot, nout, out_removed, nrem):
    """Faces with an angle under 1 degree among the ``nout`` faces a plan writes, less those among the ``nrem``
    faces it removes: how many the step would add to the mesh; and how many of the written ones have a root
    (``out_froot``, a face of the mesh) with no angle under 1 degree. A written face's corner ``v`` is vertex
    slot ``v`` when ``v >= 0``, else the plan's new vertex ``-v - 1`` (row ``-v - 1`` of ``out_vpos``).
    Returns (added, written in a root that is no sliver)."""
    n = 0
    fresh = 0
    pts = np.empty((3, 3))
    for i in range(nout):
        for c in range(3):
            v = out_fvert[i, c]
            for k in range(3):
                pts[c, k] = vertex_pos[v, k] if v >= 0 else out_vpos[-v - 1, k]
        if _sin_min_angle(pts[0], pts[1], pts[2]) < _SIN_1DEG:
            n += 1
            if not _is_sliver(vertex_pos, face_vert, out_froot[i]):
                fresh += 1
    for i in range(nrem):
        if _is_sliver(vertex_pos, face_vert, out_removed[i]):
            n -= 1
    return n, fresh


@njit(cache=True, nogil=True)
def plan_tear(tip0, end0, tip1, end1, width, has_prev, prev_plane, prev_tip_con, prev_end_con, prev_cap_con,
              prev_corners, motion_tol, margin, planes, cons, ncons, boxes, box_cons, nbox_cons, lo, hi, normal,
              motion, next_plane, next_tip_con, next_end_con, next_cap_con, next_corners,
              grid_origin, inv_cell, head, entry_face, entry_next, stamp, stamp_value, slack, cells, cand,
              vertex_pos, face_vert, face_alive, snap_base, snap_rel, snap_cap, snap_plane, vmap, face_origin,
              first_new, bary_out, need_min, out_vpos, out_fvert, out_froot, out_fbary, out_removed, out_lip_v,
              out_lip_dir, counts, info):
    """Cut pieces (arguments as :func:`pieces_kernel`), then the alive faces near them (as :func:`grid_query`,
    into ``cand``), then the plan over those (as :func:`plan_step`, on the first :func:`plan_need` rows of the
    output buffers). ``info`` (int64 (N_INFO,)) says how far it got and, for a whole plan, how many faces under 1
    degree it adds and how many it writes in a root that is none (:func:`plan_slivers`); ``counts`` is the plan's."""
    for k in range(N_INFO):
        info[k] = 0
    for k in range(N_COUNTS):
        counts[k] = 0
    npieces, nboxes = pieces_kernel(tip0, end0, tip1, end1, width, has_prev, prev_plane, prev_tip_con, prev_end_con,
                                    prev_cap_con, prev_corners, motion_tol, margin, planes, cons, ncons, boxes,
                                    box_cons, nbox_cons, lo, hi, normal, motion, next_plane, next_tip_con,
                                    next_end_con, next_cap_con, next_corners)
    info[PLAN_PIECES] = npieces
    info[PLAN_BOXES] = nboxes
    if npieces == 0:
        info[PLAN_STATUS] = NO_SWEEP
        return
    nc = grid_query(vertex_pos, face_vert, face_alive, lo, hi, grid_origin, inv_cell, head, entry_face, entry_next,
                    stamp, stamp_value, cand, slack, cells)
    if nc < 0:
        info[PLAN_STATUS] = CAND_FULL
        return
    info[PLAN_CANDIDATES] = nc
    if nc == 0:
        return
    need = plan_need(nc, need_min)
    info[PLAN_NEED] = need
    if need > out_vpos.shape[0]:
        info[PLAN_STATUS] = OUT_FULL
        return
    plan_step(vertex_pos, face_vert, cand[:nc], planes[:npieces], cons[:npieces], ncons[:npieces], boxes[:nboxes],
              box_cons[:nboxes], nbox_cons[:nboxes], nboxes, lo, hi, snap_base, snap_rel, snap_cap, snap_plane, vmap,
              face_origin, first_new, bary_out, out_vpos[:need], out_fvert[: 4 * need], out_froot[: 4 * need],
              out_fbary[: 4 * need], out_removed[: 4 * need], out_lip_v[: 2 * need], out_lip_dir[: 2 * need],
              counts)
    if counts[STATUS] == OK:
        info[PLAN_SLIVERS], info[PLAN_NEW_SLIVERS] = plan_slivers(
            vertex_pos, face_vert, out_vpos, out_fvert, out_froot, counts[N_FACES_OUT], out_removed, counts[N_REMOVED])


def flush_if_stale(dispatcher, sources) -> bool:
    """Empty ``dispatcher``'s on-disk cache when one of the files ``sources`` is newer than it; return whether
    it did. numba compares a cached kernel against its own file only, though the cache holds the code of every
    kernel it calls."""
    cache = getattr(dispatcher, "_cache", None)
    index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
    if index is None or not os.path.exists(index):
        return False
    if max(os.stat(path).st_mtime for path in sources) <= os.stat(index).st_mtime:
        return False
    cache.flush()
    return True


flush_if_stale(plan_tear, [blade.__file__, grid.__file__, kernels.__file__])
