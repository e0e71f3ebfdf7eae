"""The tear engine: blade samples in, change records out.

Each step plans the change in one compiled call (:func:`plan_tear`: the blade's cut pieces, the candidate
faces near them from a :class:`FaceGrid`, and the :func:`plan_step` kernel) into preallocated buffers, then
makes the plan its :class:`ChangeRecord` and applies it to the :class:`TissueMesh` (the only way the mesh
changes) in a second one (:func:`commit_kernel`: slots reserved, the record numbered, its topology applied and
its faces entered in the grid). The mesh then interpolates the corner attributes of the written faces. A step
costs in proportion to the torn region, not to the mesh.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numba import njit

from lacero_protocol.change import ChangeRecord

from ..mesh import tissue
from ..mesh.tissue import SKIN_JOINTS, SKIN_WEIGHTS, UNIT_ATTRIBUTES, TissueMesh, apply_kernel, reserve_kernel
from ..tolerances import Tolerances
from . import grid, kernels
from .blade import NO_PREV, BoxEnd, PieceBuffers, new_box_end
from .grid import FaceGrid, grid_insert
from .plan import (CAND_FULL, N_INFO, NO_SWEEP, OUT_MIN, PLAN_NEED, PLAN_NEW_SLIVERS, PLAN_SLIVERS, PLAN_STATUS,
                   PLANNED, flush_if_stale, plan_tear)

log = logging.getLogger(__name__)

#: A step whose plan would add faces under 1 degree to the mesh, one of them cut from a face that was none, is
#: planned again with its snap distances times each of these in turn, until a plan adds none; the plan that adds
#: the fewest is kept (the first of equals). So is a step whose plan has a chord walk that gave up (a defect:
#: part of a chord left uncut), until a plan has none; fewer defects count before fewer faces. A snap that
#: cleans one place puts a point a snap away from a feature in another: where the cut runs close beside a thin
#: face, a point kept off the feature gives the room to mend it that one snapped onto it takes away. The first
#: five mend most such steps; the seven after them mend a few more (1 in 20 000 random-stroke steps). Pieces of
#: a face that was under 1 degree already are no reason to plan again: on a tissue made of such faces every step
#: would be planned thirteen times over.
FINER_SNAPS = (0.7, 0.5, 0.35, 0.25, 0.125, 0.9, 0.8, 0.6, 0.42, 0.3, 0.18, 0.06)

#: Where none of those mends a step, it is planned with each of these (snap distance, plane, relative snap)
#: factors (see :meth:`Tolerances.scaled`): a plane snap a tenth of the mesh's, so that vertices near the plane
#: no longer count as lying on it and the cut passes beside them, with the other snaps as they were (the relative
#: one halved) or 1.1 times as far (but under 0.001 of the extent). On random strokes, where every finer snap
#: left a face under 1 degree, these mend most (on the bunny and the creased box at width 0, on spot at 2 mm).
OTHER_SNAPS = ((1.0, 0.1, 0.5), (1.1, 0.1, 1.0))


@dataclass(frozen=True)
class BladeSample:
    """The blade's cutting edge at one instant, in mesh space (metres)."""

    tip: np.ndarray
    end: np.ndarray
    active: bool = True


@dataclass
class _Stroke:
    prev: BladeSample
    index: int
    box_end: BoxEnd | None = None
    spare: BoxEnd | None = None  # where the next box's end goes (a width > 0 keeps two and swaps them)
    length: float = 0.0


# the arrays of a step that changed nothing (no rows: shared by every such step)
_NO_LIPS = (np.zeros(0, np.int32), np.zeros((0, 3)))
_NO_CORNERS = np.zeros((0, 3), np.int32)


@dataclass
class StepResult:
    """One step's change record, plus what a particle map needs to follow it.

    ``root_corners`` and ``removed_corners`` are the corners (before the change) of each written face's root
    and of each removed face; ``plane`` (n, d) is the swept surface's plane; ``lip_slots``/``lip_dirs`` are
    the vertices of a width-0 cut's lips with the direction away from the other lip; ``quad`` is the swept
    quad (tip0, end0, end1, tip1, the second blade projected on the plane) and ``stroke`` the number of the
    stroke the step belongs to."""

    record: ChangeRecord
    defects: int
    root_corners: np.ndarray = field(default_factory=lambda: _NO_CORNERS)
    removed_corners: np.ndarray = field(default_factory=lambda: _NO_CORNERS)
    lip_slots: np.ndarray = field(default_factory=lambda: _NO_LIPS[0])
    lip_dirs: np.ndarray = field(default_factory=lambda: _NO_LIPS[1])
    stroke: int = -1
    #: the plane tolerance the step was planned with (the engine's, or another: see FINER_SNAPS and
    #: OTHER_SNAPS); a vertex nearer the plane than this lies on it
    plane_tol: float = 0.0
    #: (tip0, end0, end1, tip1, normal) of the swept quad; plane and quad are made from it when first asked for
    #: (by the particle map, after the delta is out)
    sweep: tuple | None = None

    @cached_property
    def _plane_quad(self):
        if self.sweep is None:
            return None, None
        *corners, n = self.sweep
        quad = np.array(corners)
        off = quad @ n
        quad[2:] -= (off[2:, None] - off[0]) * n  # the second blade projected onto the plane
        return np.array((n[0], n[1], n[2], off[0])), quad

    @property
    def plane(self) -> np.ndarray | None:
        return self._plane_quad[0]

    @property
    def quad(self) -> np.ndarray | None:
        return self._plane_quad[1]


class TearEngine:
    """Tears one :class:`TissueMesh` along streams of blade samples.

    Args:
        mesh: the tissue to tear (changed in place, only through change records).
        width: gap width in mesh units; 0 splits the mesh along the cut, > 0 removes the gap.
        tolerances: defaults to :meth:`Tolerances.for_extent` of the mesh.
        record_lips: keep the lips of width-0 tears for :meth:`open` (off by default: a long-running session
            would keep them forever).
    """

    def __init__(self, mesh: TissueMesh, width: float = 0.0, tolerances: Tolerances | None = None,
                 record_lips: bool = False):
        if not (width >= 0.0 and np.isfinite(width)):
            raise ValueError(f"width must be a finite number >= 0, got {width!r}")
        self.mesh = mesh
        self.width = float(width)
        self.record_lips = record_lips
        self.tol = tolerances or Tolerances.for_extent(mesh.extent())
        #: the tolerances a step is planned again with, in turn (see FINER_SNAPS and OTHER_SNAPS)
        top = self.tol.widest_snap_factor()
        self._replan_tols = [self.tol.finer(f) for f in FINER_SNAPS] + [
            self.tol.scaled(min(snap, top), plane, rel) for snap, plane, rel in OTHER_SNAPS]
        #: steps planned again with other snaps (see FINER_SNAPS), and of those, the steps that still add a face
        #: under 1 degree
        self.replanned = 0
        self.slivers_left = 0
        #: how far beyond the swept region a step's query box reaches (a snap reaches 2 snap caps)
        self.margin = 2.0 * self.tol.snap_cap + 1e-9 * self.tol.extent
        faces = mesh.alive_faces()
        fv = mesh.face_vert[faces]
        edge = np.linalg.norm(mesh.vertex_pos[fv] - mesh.vertex_pos[np.roll(fv, 1, axis=1)], axis=-1)
        self.grid = FaceGrid(mesh.vertex_pos, mesh.face_vert, mesh.face_alive,
                             cell=max(2.0 * float(np.median(edge)), self.tol.extent / 512.0))
        self._vmap = np.full(mesh.vertex_capacity, -1, np.int32)
        self._cand = np.empty(1024, np.int32)
        self._out_cap = 0
        self._alloc_out(OUT_MIN * 16)
        self._info = np.zeros(N_INFO, np.int64)
        # one stroke per blade (key), so several tools can tear the same mesh at once
        self._strokes: dict[object, _Stroke] = {}
        self._stroke_count = 0
        self._pieces = PieceBuffers()
        # lips of width-0 tears, for the opening: chunks of (vertex slots, direction away from the other lip,
        # stroke, arc length along the stroke); later chunks win for a vertex torn again
        self._lips: list[tuple[np.ndarray, np.ndarray, int, np.ndarray]] = []
        self.defects = 0
        # vertex slots from here on are the tears' own; the input face each face slot was cut from
        self._first_new = mesh.vertex_count
        self._origin = np.arange(mesh.face_capacity, dtype=np.int32)
        # faces written where a point is dropped extrapolate their corners from a root: exact for linear
        # attributes, close for renormalised ones, so the latter limit how far
        renormalised = any(name in UNIT_ATTRIBUTES or name in (SKIN_JOINTS, SKIN_WEIGHTS)
                           for name in mesh.corner_attr)
        self._bary_out = kernels.BARY_OUT_RENORMALISED if renormalised else math.inf
        #: extra reach of grid queries: how far vertices may have moved since their faces were entered
        self.grid_slack = 0.0

    def _alloc_out(self, cap: int) -> None:
        self._out_cap = cap
        self._out_vpos = np.empty((cap, 3))
        self._out_fvert = np.empty((4 * cap, 3), np.int64)
        self._out_froot = np.empty(4 * cap, np.int64)
        self._out_fbary = np.empty((4 * cap, 3, 3))
        self._out_removed = np.empty(4 * cap, np.int64)
        self._out_lip_v = np.empty(2 * cap, np.int64)
        self._out_lip_dir = np.empty((2 * cap, 3))
        self._counts = np.zeros(kernels.N_COUNTS, np.int64)

    # -- public ----------------------------------------------------------------------------------------------

    @property
    def tearing(self) -> bool:
        """Whether a stroke is under way (a blade's last sample was active)."""
        return bool(self._strokes)

    def end_stroke(self, key=None) -> None:
        """End the stroke of blade ``key``: its next active sample starts a new stroke."""
        self._strokes.pop(key, None)

    def step(self, sample: BladeSample, key=None) -> StepResult:
        """Tear from blade ``key``'s previous sample to this one (if both are active) and apply the change."""
        if not sample.active:
            self.end_stroke(key)
            return StepResult(ChangeRecord.empty(self.mesh.version), 0)
        stroke = self._strokes.get(key)
        if stroke is None:
            self._strokes[key] = _Stroke(sample, self._stroke_count)
            self._stroke_count += 1
            return StepResult(ChangeRecord.empty(self.mesh.version), 0)
        prev = stroke.prev
        if self.width > 0 and stroke.spare is None:
            stroke.spare = new_box_end()
        planned = self._plan(prev, sample, stroke)
        if not planned:  # a blade that did not move: keep tearing from where it was
            return StepResult(ChangeRecord.empty(self.mesh.version), 0)
        tol = self.tol
        slivers = self._info[PLAN_SLIVERS] > 0 and self._info[PLAN_NEW_SLIVERS] > 0
        if slivers or self._counts[kernels.N_DEFECTS] > 0:
            tol = self._plan_again(prev, sample, stroke, slivers)
        stroke.prev = sample
        if self.width > 0:
            stroke.box_end, stroke.spare = stroke.spare, stroke.box_end
        u0 = stroke.length
        mx, my, mz = self._pieces.motion.tolist()
        stroke.length += math.sqrt(mx * mx + my * my + mz * mz)
        return self._tear(prev, sample, u0, stroke.index, tol.plane)

    # -- internals -------------------------------------------------------------------------------------------

    def _plan_again(self, prev: BladeSample, sample: BladeSample, stroke: _Stroke, slivers: bool) -> Tolerances:
        """Plan the step again with other snaps (:data:`FINER_SNAPS`, then :data:`OTHER_SNAPS`) and keep the plan
        with the fewest chord walks that gave up (defects), then the fewest faces under 1 degree added; called
        when the plan with the mesh's own tolerances has a defect, or (``slivers``) adds such a face, one of them
        new (cut from a face that was none). Stops at the first plan with no defect that adds no such face (if
        ``slivers``) or no more than the first plan (if not). Returns the tolerances of the plan kept."""
        self.replanned += 1

        def score():
            return int(self._counts[kernels.N_DEFECTS]), int(self._info[PLAN_SLIVERS])

        best, best_tol, last = score(), None, None
        # planned again for a defect alone, a plan may add no more faces under 1 degree than the first did
        enough = 0 if slivers else max(best[1], 0)
        for tol in self._replan_tols:
            self._plan(prev, sample, stroke, tol)
            last = tol
            s = score()
            if s < best:
                best, best_tol = s, tol
            if s[0] == 0 and s[1] <= enough:
                break
        if best[1] > enough:
            self.slivers_left += 1
        if last is not best_tol:  # the buffers hold the last plan: make the best one again
            self._plan(prev, sample, stroke, best_tol)
        return best_tol or self.tol

    def _plan(self, prev: BladeSample, sample: BladeSample, stroke: _Stroke, tol: Tolerances | None = None) -> bool:
        """Plan the step from ``prev`` to ``sample`` (see :func:`plan_tear`) with the snap distances of ``tol``
        (default: the engine's), growing buffers until they are big enough; False when the blade swept
        nothing. The plan is in ``self._counts`` (all zero when no face was near) and the output buffers; the
        cut pieces in ``self._pieces``. It changes nothing else, so a step may be planned again."""
        m, g, b = self.mesh, self.grid, self._pieces
        tol = tol or self.tol
        if len(self._vmap) < m.vertex_capacity:
            self._vmap = np.full(m.vertex_capacity, -1, np.int32)
        p = stroke.box_end or NO_PREV
        nxt = stroke.spare if self.width > 0 else NO_PREV
        need_min = 0
        info = self._info
        while True:
            plan_tear(prev.tip, prev.end, sample.tip, sample.end, self.width, stroke.box_end is not None, p.plane,
                      p.tip_con, p.end_con, p.cap_con, p.corners, tol.motion, self.margin, b.planes, b.cons, b.ncons,
                      b.boxes, b.box_cons, b.nbox_cons, b.lo, b.hi, b.normal, b.motion, nxt.plane, nxt.tip_con,
                      nxt.end_con, nxt.cap_con, nxt.corners, g.origin, g.inv_cell, g.head, g.entry_face,
                      g.entry_next, g.stamp, g.next_stamp(), float(self.grid_slack), g.cells, self._cand,
                      m.vertex_pos, m.face_vert, m.face_alive, tol.snap_base, tol.snap_rel, tol.snap_cap, tol.plane,
                      self._vmap, self._origin, self._first_new, self._bary_out, need_min, self._out_vpos,
                      self._out_fvert, self._out_froot, self._out_fbary, self._out_removed, self._out_lip_v,
                      self._out_lip_dir, self._counts, info)
            status = info[PLAN_STATUS]
            if status == PLANNED:
                if self._counts[kernels.STATUS] == kernels.OK:
                    return True
                need_min = 2 * int(info[PLAN_NEED])  # the plan's local mesh overflowed: give it more room
                if need_min > self._out_cap:
                    self._alloc_out(need_min)
            elif status == NO_SWEEP:
                return False
            elif status == CAND_FULL:
                self._cand = np.empty(2 * len(self._cand), np.int32)
            else:  # OUT_FULL
                self._alloc_out(int(info[PLAN_NEED]))

    def _tear(self, prev: BladeSample, sample: BladeSample, u0: float, stroke: int, plane_tol: float) -> StepResult:
        m = self.mesh
        c = self._counts.tolist()
        nnew, nout, nrem, nlip, defects = (c[kernels.N_NEW_VERTICES], c[kernels.N_FACES_OUT], c[kernels.N_REMOVED],
                                           c[kernels.N_LIPS], c[kernels.N_DEFECTS])
        self.defects += defects
        if nout == 0 and nrem == 0:
            return StepResult(ChangeRecord.empty(m.version), defects)
        record, root_corners, removed_corners, lip_slots, self._origin = commit_plan(
            m, self.grid, self._origin, self._out_vpos, self._out_fvert, self._out_froot, self._out_fbary,
            self._out_removed, self._out_lip_v, nnew, nout, nrem, nlip)
        lip_dirs = _NO_LIPS[1]
        if nlip:
            lip_dirs = self._out_lip_dir[:nlip].copy()
            if self.record_lips:
                self._lips.append((lip_slots, lip_dirs, stroke, (0.5 * (prev.tip + prev.end),
                                                                 self._pieces.motion.copy(), u0)))
        return StepResult(record, defects, root_corners, removed_corners, lip_slots, lip_dirs, stroke,
                          plane_tol, (prev.tip, prev.end, sample.end, sample.tip, self._pieces.normal.copy()))

    def rebuild_grid(self) -> None:
        """Re-enter every face at its current position (after the tissue moved) and reset the slack."""
        m = self.mesh
        self.grid.rebuild(m.vertex_pos, m.face_vert, m.face_alive)
        self.grid_slack = 0.0

    def lips(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every lip vertex of the width-0 tears so far: (slots, direction away from the other lip (n, 3),
        stroke index, arc length along the stroke), the latest entry for a vertex torn more than once."""
        if not self._lips:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0)
        slots = np.concatenate([c[0] for c in self._lips])
        dirs = np.concatenate([c[1] for c in self._lips])
        stroke = np.concatenate([np.full(len(c[0]), c[2]) for c in self._lips])
        u = []
        for c_slots, _, _, (mid, motion, u0) in self._lips:
            step_len = float(np.linalg.norm(motion))
            if step_len > 0:
                along = (self.mesh.vertex_pos[c_slots] - mid) @ (motion / step_len)
                u.append(u0 + np.clip(along, 0.0, step_len))
            else:
                u.append(np.full(len(c_slots), u0))
        u = np.concatenate(u)
        # keep the last entry per vertex
        rev = slots[::-1]
        _, first = np.unique(rev, return_index=True)
        keep = len(slots) - 1 - first
        return slots[keep], dirs[keep], stroke[keep], u[keep]

    def open(self, distance: float) -> None:
        """Push the lips of every width-0 stroke apart by up to ``distance`` each, tapering to zero at the
        stroke's ends (a sine profile over the stroke's length). Moves vertices; call after tearing."""
        if not (distance >= 0.0 and np.isfinite(distance)):
            raise ValueError(f"opening distance must be a finite number >= 0, got {distance!r}")
        if distance == 0.0:
            return
        if not self.record_lips:
            raise ValueError("this engine was made with record_lips=False: it kept no lips to open")
        slots, dirs, strokes, u = self.lips()
        offsets = np.zeros((len(slots), 3))
        for s in np.unique(strokes):
            idx = np.flatnonzero(strokes == s)
            span = u[idx].max() - u[idx].min()
            if span <= 0:
                continue
            f = np.sin(np.pi * (u[idx] - u[idx].min()) / span)
            offsets[idx] = distance * f[:, None] * dirs[idx]
        self.mesh.vertex_pos[slots] += offsets


@njit(cache=True, nogil=True)
def _slot(v, base):
    """The vertex slot of a step's output vertex ``v``: >= 0 is a slot already, -k-1 is the k-th new vertex,
    which goes to slot ``base + 1 + k``."""
    return v if v >= 0 else base - v


@njit(cache=True, nogil=True)
def number_kernel(out_fvert, out_froot, out_lip_v, base, face_vert, removed, face_origin, face_ids, fv, froot,
                  root_corners, removed_corners, lip_slots):
    """The plan's output in the record's terms, in one pass, into the arrays ``fv`` .. ``lip_slots`` (their
    lengths are the counts): the written faces' corners as vertex slots (see :func:`_slot`) and roots; the
    corners the roots and the ``removed`` faces have now (before the record is applied); the lip vertices'
    slots. Also enters the input face each written face was cut from in ``face_origin`` at its slot
    ``face_ids`` (every root's entry is read before any is written)."""
    nout = fv.shape[0]
    origin = np.empty(nout, np.int32)
    for i in range(nout):
        r = out_froot[i]
        froot[i] = r
        origin[i] = face_origin[r]
        for k in range(3):
            fv[i, k] = _slot(out_fvert[i, k], base)
            root_corners[i, k] = face_vert[r, k]
    for i in range(nout):
        face_origin[face_ids[i]] = origin[i]
    for i in range(removed.shape[0]):
        for k in range(3):
            removed_corners[i, k] = face_vert[removed[i], k]
    for i in range(lip_slots.shape[0]):
        lip_slots[i] = _slot(out_lip_v[i], base)


def commit_plan(m: TissueMesh, g: FaceGrid, origin, out_vpos, out_fvert, out_froot, out_fbary, out_removed,
                out_lip_v, nnew: int, nout: int, nrem: int, nlip: int):
    """Make a plan (the output buffers of :func:`plan_step`, with its counts) the change record and apply it to
    ``m``, entering its faces in ``g``: :func:`commit_kernel`, after growing the mesh when it has too little
    room, then the mesh's attributes (:meth:`TissueMesh.applied`). ``origin`` is the input face of each face
    slot (grown, when the faces grew, into the array returned). Returns (record, root_corners, removed_corners,
    lip_slots, origin)."""
    # The record's arrays are its own (it outlives the step's buffers); made here, since a kernel's returned
    # arrays cost about 2 us each to box, and filled by commit_kernel, which also applies the record's
    # topology and enters its faces in the grid: one compiled call for what took four and their glue.
    vids, vpos, removed, fids = (np.empty(nnew, np.int32), np.empty((nnew, 3)), np.empty(nrem, np.int32),
                                 np.empty(nout, np.int32))
    fv, froot, fbary = np.empty((nout, 3), np.int32), np.empty(nout, np.int32), np.empty((nout, 3, 3))
    root_corners, removed_corners = np.empty((nout, 3), np.int32), np.empty((nrem, 3), np.int32)
    lip_slots = np.empty(nlip, np.int32)
    while True:
        status, nfree, nv, nf, nentries = commit_kernel(
            out_vpos, out_fvert, out_froot, out_fbary, out_removed, out_lip_v, m.vertex_pos, m.face_vert,
            m.face_alive, m.free_stack, m.nfree, m.vertex_count, m.face_high, origin, g.origin, g.inv_cell, g.head,
            g.entry_face, g.entry_next, g.nentries, g.cells, vids, vpos, removed, fids, fv, froot, fbary,
            root_corners, removed_corners, lip_slots)
        if status == COMMITTED:
            break
        # too little room (nothing was changed): grow what was short and commit again
        m.make_room(nv, nf, nfree)
        if nf > len(origin):
            grown = np.arange(max(nf, m.face_capacity), dtype=np.int32)
            grown[: len(origin)] = origin
            origin = grown
    record = ChangeRecord(m.version + 1, vids, vpos, removed, fids, fv, froot, fbary)
    m.applied(record, nfree, nv, nf)
    g.entered(nentries, m.vertex_pos, m.face_vert, m.face_alive)
    return record, root_corners, removed_corners, lip_slots, origin


#: commit_kernel's status: the record is made and applied, or (nothing changed) the mesh needs more room
COMMITTED = 0
NEED_ROOM = 1


@njit(cache=True, nogil=True)
def commit_kernel(out_vpos, out_fvert, out_froot, out_fbary, out_removed, out_lip_v, vertex_pos, face_vert,
                  face_alive, free, nfree, vertex_count, face_high, face_origin, grid_origin, inv_cell, head,
                  entry_face, entry_next, nentries, cells, vids, vpos, removed, fids, fv, froot, fbary, root_corners,
                  removed_corners, lip_slots):
    """A planned step made into its change record and applied, in one pass: the record's arrays (``vids`` ..
    ``fbary``; their lengths are the plan's counts) with the slots :func:`reserve_kernel` gives and the
    numbering of :func:`number_kernel` (which also fills ``root_corners``, ``removed_corners``, ``lip_slots``
    and ``face_origin``), then the record applied by :func:`apply_kernel`, then its faces entered in the grid
    by :func:`grid_insert`: the kernels that :meth:`TissueMesh.reserve_faces`, :meth:`TissueMesh.apply` and
    :meth:`FaceGrid.insert` call, and the numbering, without the Python between them.

    Returns (status, free stack size, vertex slots needed, face slots needed, grid entries or -1 for a full
    pool). With NEED_ROOM nothing was changed: the arrays (vertices, faces, ``face_origin``, the free stack)
    must first hold the sizes returned."""
    nnew, nrem, nout = vids.shape[0], removed.shape[0], fids.shape[0]
    for i in range(nrem):
        removed[i] = out_removed[i]
    nfree_left = reserve_kernel(removed, free, nfree, face_alive, face_high, fids)
    nv = vertex_count + nnew
    nf = face_high
    for i in range(nout):
        nf = max(nf, fids[i] + 1)
    if nv > vertex_pos.shape[0] or nf > face_vert.shape[0] or nf > face_origin.shape[0] \
            or nfree_left + nrem > free.shape[0]:
        return NEED_ROOM, nfree_left + nrem, nv, nf, nentries
    base = vertex_count - 1  # the plan numbers its k-th new vertex -k-1; it goes to slot base + 1 + k
    for k in range(nnew):
        vids[k] = vertex_count + k
        for c in range(3):
            vpos[k, c] = out_vpos[k, c]
    for i in range(nout):
        for c in range(3):
            for r in range(3):
                fbary[i, c, r] = out_fbary[i, c, r]
    number_kernel(out_fvert, out_froot, out_lip_v, base, face_vert, removed, face_origin, fids, fv, froot,
                  root_corners, removed_corners, lip_slots)
    nfree_out, nv, nf = apply_kernel(vids, vpos, removed, fids, fv, vertex_pos, face_vert, face_alive, free,
                                     nfree_left)
    n = grid_insert(vertex_pos, face_vert, fids, grid_origin, inv_cell, head, entry_face, entry_next, nentries,
                    cells)
    return COMMITTED, nfree_out, nv, nf, n


def timed_steps(engine: TearEngine, samples) -> list[float]:
    """Run samples through the engine; return the wall time of each tearing step in milliseconds."""
    times = []
    prev_active = False
    for s in samples:
        t0 = time.perf_counter()
        engine.step(s)
        dt = (time.perf_counter() - t0) * 1e3
        if s.active and prev_active:
            times.append(dt)
        prev_active = s.active
    return times


# commit_kernel's cache holds the code of the kernels it calls in those two files (see flush_if_stale)
flush_if_stale(commit_kernel, [tissue.__file__, grid.__file__])
