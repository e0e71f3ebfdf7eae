"""The tear engine: blade samples in, change records out.

Each step finds the candidate faces near the swept region in a :class:`FaceGrid`, plans the change with the
:func:`plan_step` kernel into preallocated buffers, reserves slots for the new vertices and faces, and applies
the resulting :class:`ChangeRecord` to the :class:`TissueMesh` (the only way the mesh changes). The grid is
then told about the new faces. A step costs in proportion to the torn region, not to the mesh.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from lacero_protocol.change import ChangeRecord

from ..mesh.tissue import TissueMesh
from ..tolerances import Tolerances
from . import kernels
from .blade import BoxEnd, StepPieces, step_pieces
from .grid import FaceGrid

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BladeSample:
    """The blade's cutting edge at one instant, in mesh space (metres)."""

    tip: np.ndarray
    end: np.ndarray
    active: bool = True


@dataclass
class StepResult:
    record: ChangeRecord
    defects: int


class TearEngine:
    """Tears one :class:`TissueMesh` along streams of blade samples.

    Args:
        mesh: the tissue to tear (changed in place, only through change records).
        width: gap width in mesh units; 0 splits the mesh along the cut, > 0 removes the gap.
        tolerances: defaults to :meth:`Tolerances.for_extent` of the mesh.
    """

    def __init__(self, mesh: TissueMesh, width: float = 0.0, tolerances: Tolerances | None = None):
        if not (width >= 0.0 and np.isfinite(width)):
            raise ValueError(f"width must be a finite number >= 0, got {width!r}")
        self.mesh = mesh
        self.width = float(width)
        self.tol = tolerances or Tolerances.for_extent(mesh.extent())
        faces = mesh.alive_faces()
        fv = mesh.face_vert[faces]
        edge = np.linalg.norm(mesh.vertex_pos[fv] - mesh.vertex_pos[np.roll(fv, 1, axis=1)], axis=-1)
        self.grid = FaceGrid(mesh.vertex_pos, mesh.face_vert, mesh.face_alive,
                             cell=max(2.0 * float(np.median(edge)), self.tol.extent / 512.0))
        self._vmap = np.full(mesh.vertex_capacity, -1, np.int32)
        self._cand = np.empty(1024, np.int32)
        self._out_cap = 256
        self._alloc_out(self._out_cap)
        self._prev: BladeSample | None = None
        self._box_end: BoxEnd | None = None
        self.stroke = -1
        self._stroke_len = 0.0
        # lips of width-0 tears, for the opening: vertex slot -> direction away from the other lip
        self.lip_dir = np.zeros((mesh.vertex_capacity, 3))
        self.lip_stroke = np.full(mesh.vertex_capacity, -1, np.int64)
        self.lip_u = np.zeros(mesh.vertex_capacity)
        self.defects = 0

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

    def end_stroke(self) -> None:
        self._prev = None
        self._box_end = None

    def step(self, sample: BladeSample) -> StepResult:
        """Tear from the previous sample to this one (if both are active) and apply the change."""
        if not sample.active:
            self.end_stroke()
            return StepResult(ChangeRecord.empty(self.mesh.version), 0)
        prev, self._prev = self._prev, sample
        if prev is None:
            self.stroke += 1
            self._stroke_len = 0.0
            return StepResult(ChangeRecord.empty(self.mesh.version), 0)
        margin = 2.0 * self.tol.snap_cap + 1e-9 * self.tol.extent
        pieces = step_pieces(prev.tip, prev.end, sample.tip, sample.end, self.width, self._box_end,
                             self.tol.motion, margin)
        if pieces is None:
            self._prev = prev  # a blade that did not move: keep tearing from where it was
            return StepResult(ChangeRecord.empty(self.mesh.version), 0)
        self._box_end = pieces.box_end
        u0 = self._stroke_len
        self._stroke_len += float(np.linalg.norm(pieces.motion))
        return self._tear(pieces, prev, u0)

    # -- internals -------------------------------------------------------------------------------------------

    def _query(self, pieces: StepPieces) -> np.ndarray:
        m = self.mesh
        while True:
            n = self.grid.query(m.vertex_pos, m.face_vert, m.face_alive, pieces.lo, pieces.hi, self._cand)
            if n >= 0:
                return self._cand[:n]
            self._cand = np.empty(2 * len(self._cand), np.int32)

    def _tear(self, pieces: StepPieces, prev: BladeSample, u0: float) -> StepResult:
        m = self.mesh
        cand = self._query(pieces)
        if len(cand) == 0:
            return StepResult(ChangeRecord.empty(m.version), 0)
        if len(self._vmap) < m.vertex_capacity:
            self._vmap = np.full(m.vertex_capacity, -1, np.int32)
        need = max(self._out_cap, 8 * len(cand) + 64)
        if need > self._out_cap:
            self._alloc_out(need)
        tol = self.tol
        while True:
            kernels.plan_step(m.vertex_pos, m.face_vert, cand, pieces.planes, pieces.cons, pieces.ncons,
                              pieces.boxes, pieces.box_cons, pieces.nbox_cons, len(pieces.boxes),
                              tol.snap_base, tol.snap_rel, tol.snap_cap, tol.plane, self._vmap,
                              self._out_vpos, self._out_fvert, self._out_froot, self._out_fbary,
                              self._out_removed, self._out_lip_v, self._out_lip_dir, self._counts)
            status = int(self._counts[kernels.STATUS])
            if status == kernels.OK:
                break
            self._alloc_out(2 * self._out_cap)
        c = self._counts
        nnew, nout, nrem, nlip = (int(c[kernels.N_NEW_VERTICES]), int(c[kernels.N_FACES_OUT]),
                                  int(c[kernels.N_REMOVED]), int(c[kernels.N_LIPS]))
        defects = int(c[kernels.N_DEFECTS])
        self.defects += defects
        if nout == 0 and nrem == 0:
            return StepResult(ChangeRecord.empty(m.version), defects)
        removed = self._out_removed[:nrem].astype(np.int32)
        vids = m.reserve_vertices(nnew)
        fids = m.reserve_faces(nout, removed)
        fv = self._out_fvert[:nout]
        fv = np.where(fv >= 0, fv, vids[np.maximum(-fv - 1, 0)] if nnew else fv).astype(np.int32)
        record = ChangeRecord(
            version=m.version + 1,
            vertex_ids=vids,
            vertex_pos=self._out_vpos[:nnew].copy(),
            face_removed=removed,
            face_ids=fids,
            face_vert=fv,
            face_root=self._out_froot[:nout].astype(np.int32),
            face_bary=self._out_fbary[:nout].copy(),
        )
        m.apply(record)
        self.grid.insert(m.vertex_pos, m.face_vert, m.face_alive, fids)
        if nlip:
            self._record_lips(nlip, vids, prev, pieces, u0)
        return StepResult(record, defects)

    def _record_lips(self, nlip: int, vids: np.ndarray, prev: BladeSample, pieces: StepPieces, u0: float):
        lv = self._out_lip_v[:nlip]
        slots = np.where(lv >= 0, lv, vids[np.maximum(-lv - 1, 0)] if len(vids) else lv)
        cap = self.mesh.vertex_capacity
        if len(self.lip_dir) < cap:
            for name, fill in (("lip_dir", 0.0), ("lip_stroke", -1), ("lip_u", 0.0)):
                old = getattr(self, name)
                new = np.full((cap,) + old.shape[1:], fill, old.dtype)
                new[: len(old)] = old
                setattr(self, name, new)
        self.lip_dir[slots] = self._out_lip_dir[:nlip]
        self.lip_stroke[slots] = self.stroke
        mid = 0.5 * (prev.tip + prev.end)
        step_len = float(np.linalg.norm(pieces.motion))
        if step_len > 0:
            along = (self.mesh.vertex_pos[slots] - mid) @ (pieces.motion / step_len)
            self.lip_u[slots] = u0 + np.clip(along, 0.0, step_len)
        else:
            self.lip_u[slots] = u0

    def open(self, distance: float) -> None:
        """Push the lips of every width-0 stroke apart by up to ``distance`` each, tapering to zero at the
        stroke's ends (a sine profile over the stroke's length). Moves vertices; call after tearing."""
        if not (distance >= 0.0 and np.isfinite(distance)):
            raise ValueError(f"opening distance must be a finite number >= 0, got {distance!r}")
        if distance == 0.0:
            return
        n = self.mesh.vertex_count
        strokes = self.lip_stroke[:n]
        for s in np.unique(strokes[strokes >= 0]):
            idx = np.flatnonzero(strokes == s)
            u = self.lip_u[idx]
            span = u.max() - u.min()
            if span <= 0:
                continue
            f = np.sin(np.pi * (u - u.min()) / span)
            self.mesh.vertex_pos[idx] += distance * f[:, None] * self.lip_dir[idx]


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
