"""The soft body of one tissue: its particles, their dynamics, the tools that push and pull them, and the
particle map kept right through tears.

Vertices follow particles: every drawn vertex is its rest position plus the blend (weights fixed at
decomposition, renormalised when its membership changes) of its particles' displacements. The body writes
those positions into the :class:`TissueMesh` it was made for, so the tear engine always cuts the tissue as
drawn, and a tear's new vertices get rest positions and weights interpolated with the same barycentric
coordinates the tear used (crossings found on the deformed mesh, applied to the rest mesh).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..mesh.tissue import TissueMesh
from ..tear.engine import StepResult
from . import kernels
from .particles import decompose, referenced_vertices

#: the default particle range as a fraction of the tissue's largest extent (0.1 on the paper's 0.75 bunny)
DEFAULT_RANGE_FRACTION = 0.1 / 0.75
_NO_HOLD_V = np.zeros(0, np.int64)
_NO_HOLD_AT = np.zeros((0, 3))
_NO_SPHERES = np.zeros((0, 4))
#: how many recent steps of a stroke a tear step's sides are decided against
HISTORY_STEPS = 4


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass(frozen=True)
class PhysicsParams:
    """Per-session soft-body parameters.

    stiffness: 1/s^2, pull of each particle toward its rest position per metre of displacement.
    damping: 1/s, velocity damping.
    coupling: 0..1, strength of the distance constraints between particles that share vertices (per step).
    d: metres, particle range (None: DEFAULT_RANGE_FRACTION of the tissue's largest extent).
    rate: Hz, physics steps (and frames) per second.
    """

    stiffness: float = 1000.0  # about 5 Hz
    damping: float = 40.0  # damping ratio about 0.6: one small overshoot, then rest
    coupling: float = 0.3
    d: float | None = None
    rate: float = 90.0
    iterations: int = 4

    def checked(self) -> "PhysicsParams":
        """These parameters, or ValueError naming the first one out of range."""
        for name, lo, hi in (("stiffness", 0.0, 1e6), ("damping", 0.0, 1e4), ("coupling", 0.0, 1.0),
                             ("rate", 10.0, 1000.0)):
            v = getattr(self, name)
            if not (_is_number(v) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name} must be a number in [{lo:g}, {hi:g}], got {v!r}")
        if self.d is not None and not (_is_number(self.d) and math.isfinite(self.d) and self.d > 0):
            raise ValueError(f"d must be a number > 0, got {self.d!r}")
        if not (isinstance(self.iterations, int) and not isinstance(self.iterations, bool)
                and 1 <= self.iterations <= 64):
            raise ValueError(f"iterations must be a whole number in [1, 64], got {self.iterations!r}")
        return self

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Grab:
    vertex: int
    offset: np.ndarray  # vertex position minus tool position when the grab began


class SoftBody:
    """Particles, dynamics and tools for one :class:`TissueMesh` (positions written into ``mesh.vertex_pos``).

    Args:
        mesh: the tissue, as it is now; its current positions become the rest shape.
        params: physics parameters; ``params.d`` None picks the default range for this tissue.
    """

    def __init__(self, mesh: TissueMesh, params: PhysicsParams | None = None):
        params = (params or PhysicsParams()).checked()
        extent = mesh.extent()
        if params.d is None:
            params = replace(params, d=DEFAULT_RANGE_FRACTION * extent)
        self.params = params
        self.mesh = mesh
        self.extent = extent
        n = mesh.vertex_count
        self.ref = np.zeros(mesh.vertex_capacity, np.int32)
        self.ref[:n] = referenced_vertices(mesh.face_vert, mesh.face_alive, n)
        dec = decompose(mesh.vertex_pos[:n], self.ref[:n] > 0, params.d)
        self.rest_v = mesh.vertex_pos.copy()
        cap, cols = mesh.vertex_capacity, dec.vm_part.shape[1]
        self.vm_part = np.zeros((cap, cols), np.int32)
        self.vm_n = np.zeros(cap, np.int32)
        self.vm_raw = np.zeros((cap, cols))
        self.vm_w = np.zeros((cap, cols))
        self.vm_part[:n], self.vm_n[:n], self.vm_raw[:n], self.vm_w[:n] = dec.vm_part, dec.vm_n, dec.vm_raw, dec.vm_w
        np_ = dec.particle_count
        self.p_high = np_
        self._alloc_particles(max(64, 4 * np_))
        self.p_rest[:np_] = dec.centroid
        self.p_pos[:np_] = dec.centroid
        self.p_count[:np_] = dec.count
        self.p_alive[:np_] = True
        self.npairs = 0
        self._rebuild_pairs()
        self.lip_dir = np.zeros((cap, 3))  # every lip vertex's fan direction, and its stroke (-1: not a lip)
        self.lip_stroke = np.full(cap, -1, np.int64)
        self._history: dict[int, tuple] = {}  # stroke -> (its recent steps, rows in use)
        self._touched = np.empty(cap, np.int64)
        self._vstamp = np.zeros(cap, np.int64)
        self._info = np.zeros(4, np.int64)
        self._build_lists(2 * int(dec.count.max(initial=1)) + 16)
        self._widest = int(dec.vm_n.max(initial=0))
        self.grabs: dict[object, _Grab] = {}
        self._drift = np.zeros(1)  # largest vertex motion since mark_grid()
        self._scratch = np.zeros((len(self.p_rest), 4))
        self.time = 0.0

    # -- storage -------------------------------------------------------------------------------------------

    def _alloc_particles(self, cap: int) -> None:
        old = getattr(self, "p_rest", None)
        arrays = dict(p_rest=(3, np.float64), p_pos=(3, np.float64), p_vel=(3, np.float64), p_mark=(3, np.float64),
                      p_target=(3, np.float64), p_count=(0, np.int64), p_alive=(0, np.bool_), p_kin=(0, np.bool_),
                      _affected=(0, np.bool_))
        for name, (cols, dtype) in arrays.items():
            new = np.zeros((cap, cols) if cols else cap, dtype)
            if old is not None:
                prev = getattr(self, name)
                new[: len(prev)] = prev
            setattr(self, name, new)
        self._scratch = np.zeros((cap, 4))
        if hasattr(self, "_plist"):
            rows = np.zeros((cap, self._plist.shape[1]), np.int32)
            rows[: len(self._plist)] = self._plist
            lens = np.zeros(cap, np.int64)
            lens[: len(self._plen)] = self._plen
            self._plist, self._plen = rows, lens

    def _build_lists(self, width: int) -> None:
        """Every particle's member list (rows of ``_plist``), ``width`` wide."""
        while True:
            self._plist = np.zeros((len(self.p_rest), width), np.int32)
            self._plen = np.zeros(len(self.p_rest), np.int64)
            longest = kernels.member_lists(self.vm_part, self.vm_n, self.mesh.vertex_count, self._plist, self._plen)
            if longest >= 0:
                self._info[3] = longest
                return
            width *= 2

    def _grow_vertices(self, cap: int) -> None:
        for name in ("rest_v", "vm_part", "vm_n", "vm_raw", "vm_w", "ref", "lip_dir", "lip_stroke", "_touched",
                     "_vstamp"):
            old = getattr(self, name)
            if len(old) >= cap:
                continue
            new = np.full((cap,) + old.shape[1:], -1 if name == "lip_stroke" else 0, old.dtype)
            new[: len(old)] = old
            setattr(self, name, new)

    def _grow_columns(self) -> None:
        cols = 2 * self.vm_part.shape[1]
        for name in ("vm_part", "vm_raw", "vm_w"):
            old = getattr(self, name)
            new = np.zeros((len(old), cols), old.dtype)
            new[:, : old.shape[1]] = old
            setattr(self, name, new)

    def _rebuild_pairs(self, only: np.ndarray | None = None, verts: np.ndarray | None = None) -> None:
        """Coupling pairs: all of them afresh, or (with ``only``, a flag per particle, and ``verts``, every
        member of a flagged particle) those of the flagged particles recomputed while the others are kept."""
        if only is not None:
            k = kernels.update_pairs(self._pairs, self._pair_len, self.npairs, only, self.vm_part, self.vm_n,
                                     verts, self.p_rest)
            if k >= 0:
                self.npairs = k
                return
        everything = np.ones(len(self.p_rest), np.bool_)
        verts = np.arange(self.mesh.vertex_count, dtype=np.int64)
        cap = max(256, 2 * len(getattr(self, "_pairs", ())), 8 * self.p_high)
        while True:
            self._pairs = np.empty((cap, 2), np.int64)
            self._pair_len = np.empty(cap)
            k = kernels.update_pairs(self._pairs, self._pair_len, 0, everything, self.vm_part, self.vm_n, verts,
                                     self.p_rest)
            if k >= 0 and 2 * k <= cap:
                break
            cap *= 2
        self.npairs = k

    @property
    def pairs(self) -> np.ndarray:
        """Coupled particle pairs (a < b), one row each."""
        return self._pairs[: self.npairs]

    @property
    def pair_len(self) -> np.ndarray:
        return self._pair_len[: self.npairs]

    # -- views ---------------------------------------------------------------------------------------------

    @property
    def particle_count(self) -> int:
        return int(self.p_alive[: self.p_high].sum())

    def alive_particles(self) -> np.ndarray:
        return np.flatnonzero(self.p_alive[: self.p_high])

    def members(self) -> dict[int, np.ndarray]:
        """Member vertex slots of every live particle (for inspection and tests)."""
        n = self.mesh.vertex_count
        vn = self.vm_n[:n]
        v = np.repeat(np.arange(n), vn)
        cols = np.concatenate([np.arange(k) for k in vn]) if n else np.zeros(0, np.int64)
        p = self.vm_part[v, cols]
        return {int(q): np.sort(v[p == q]) for q in self.alive_particles()}

    def energy(self) -> float:
        """Kinetic plus spring energy of the particles (unit mass), for checking that motion dies out."""
        a = self.alive_particles()
        disp = self.p_pos[a] - self.p_rest[a]
        return float(0.5 * (self.p_vel[a] ** 2).sum() + 0.5 * self.params.stiffness * (disp ** 2).sum())

    def max_displacement(self) -> float:
        a = self.alive_particles()
        return float(np.sqrt(((self.p_pos[a] - self.p_rest[a]) ** 2).sum(axis=1).max())) if len(a) else 0.0

    # -- parameters ----------------------------------------------------------------------------------------

    def set_params(self, **changes) -> PhysicsParams:
        """Change stiffness, damping, coupling or rate (ValueError, nothing changed, for a bad value). The
        particle range d is fixed at decomposition: a new d needs a new SoftBody."""
        if "d" in changes and changes["d"] != self.params.d:
            raise ValueError("d is fixed when the tissue is decomposed; build a new SoftBody for another d")
        new = replace(self.params, **changes).checked()
        self.params = new
        return new

    # -- tools ---------------------------------------------------------------------------------------------

    def nearest_vertex(self, point: np.ndarray) -> tuple[int, float]:
        """The surface point nearest to ``point`` as a vertex, and its distance (-1, inf: no surface).

        The face whose centroid is nearest picks the side, then its nearest corner is taken, so of the two
        coincident vertices of a lip the one on the tool's side is held."""
        m = self.mesh
        faces = m.alive_faces()
        if not len(faces):
            return -1, math.inf
        corners = m.vertex_pos[m.face_vert[faces]]  # (F, 3, 3)
        f = int(np.argmin(((corners.mean(axis=1) - point) ** 2).sum(axis=1)))
        d2 = ((corners[f] - point) ** 2).sum(axis=1)
        c = int(np.argmin(d2))
        return int(m.face_vert[faces[f], c]), float(math.sqrt(d2[c]))

    def grab(self, key, tool: np.ndarray, reach: float) -> int:
        """Pinch the surface point nearest to ``tool`` for ``key``, if it is within ``reach``; returns the
        vertex held (-1: nothing within reach)."""
        v, dist = self.nearest_vertex(tool)
        if v < 0 or dist > reach:
            return -1
        self.grabs[key] = _Grab(v, self.mesh.vertex_pos[v] - tool)
        return v

    def release(self, key) -> None:
        self.grabs.pop(key, None)

    def release_all(self) -> None:
        self.grabs.clear()

    def _holds(self, tools: dict) -> tuple[np.ndarray, np.ndarray]:
        """The held vertices and where each must go (its tool plus the grab offset), for the physics step."""
        if not self.grabs:
            return _NO_HOLD_V, _NO_HOLD_AT
        v, at = [], []
        for key, g in self.grabs.items():
            tool = tools.get(key)
            if tool is not None and self.vm_n[g.vertex] > 0:
                v.append(g.vertex)
                at.append(tool + g.offset)
        if not v:
            return _NO_HOLD_V, _NO_HOLD_AT
        return np.array(v, np.int64), np.array(at, np.float64).reshape(-1, 3)

    # -- time ----------------------------------------------------------------------------------------------

    def step(self, dt: float, tools: dict | None = None, spheres: np.ndarray | None = None) -> float:
        """Advance by ``dt`` seconds: grabbed vertices go to their tools (``tools``: key -> tool position),
        ``spheres`` (rows x, y, z, radius, mesh frame) push the surface out. Writes the vertex positions into
        the mesh; returns the largest particle speed (m/s)."""
        if len(self.rest_v) < self.mesh.vertex_capacity:  # the mesh grew outside a tear (a reset)
            self._grow_vertices(self.mesh.vertex_capacity)
        hold_v, hold_at = self._holds(tools or {})
        if spheres is None or not len(spheres):
            spheres = _NO_SPHERES
        elif spheres.dtype != np.float64 or not spheres.flags.c_contiguous:
            spheres = np.ascontiguousarray(spheres, np.float64)
        p = self.params
        vmax = kernels.physics_step(float(dt), p.stiffness, p.damping, p.coupling, p.iterations, self.p_high,
                                    self.p_rest, self.p_pos, self.p_vel, self.p_alive, self.p_kin, self.p_target,
                                    hold_v, hold_at, self._pairs, self._pair_len, self.npairs, spheres,
                                    self.mesh.vertex_count, self.rest_v, self.vm_part, self.vm_n, self.vm_w,
                                    self.mesh.vertex_pos, self._scratch, self.p_mark, self._drift)
        self.time += dt
        return vmax

    @property
    def drift(self) -> float:
        """The largest distance a drawn vertex has moved since :meth:`mark_grid`."""
        return float(self._drift[0])

    def follow_rest(self, rest: np.ndarray) -> None:
        """A new rest shape for the drawn vertex slots (``rest`` (vertex_count, 3), e.g. a skinned pose): the
        particles' rest positions follow it and their deformation rides along (call before :meth:`step`)."""
        n = self.mesh.vertex_count
        if len(self.rest_v) < self.mesh.vertex_capacity:
            self._grow_vertices(self.mesh.vertex_capacity)
        kernels.follow_rest(n, np.ascontiguousarray(rest[:n]), self.rest_v, self._plist, self._plen, self.p_high,
                            self.p_alive, self.p_rest, self.p_pos)

    def settle(self, tol: float, speed: float | None = None) -> bool:
        """If nothing holds the tissue and every particle is within ``tol`` of rest and slower than ``speed``
        (default: ``tol`` per second), put them exactly at rest (vertices back to their rest positions) and
        return True."""
        a = self.alive_particles()
        if self.grabs or not len(a):
            return False
        speed = tol if speed is None else speed
        if self.max_displacement() > tol or np.sqrt((self.p_vel[a] ** 2).sum(axis=1)).max() > speed:
            return False
        self.p_pos[a] = self.p_rest[a]
        self.p_vel[a] = 0.0
        n = self.mesh.vertex_count
        kernels.blend(n, self.rest_v, self.vm_part, self.vm_n, self.vm_w, self.p_pos, self.p_rest,
                      self.mesh.vertex_pos)
        return True

    def mark_grid(self) -> None:
        """The tear engine's face grid was rebuilt from the current positions: measure drift from here."""
        hi = self.p_high
        self.p_mark[:hi] = self.p_pos[:hi] - self.p_rest[:hi]
        self._drift[0] = 0.0

    # -- tears ---------------------------------------------------------------------------------------------

    def cut_history(self, step: StepResult) -> np.ndarray:
        """The rows of the cut history a tear step is classified against: the last HISTORY_STEPS steps of its
        stroke, this one last (rows of kernels.HISTORY_COLUMNS: plane, blade midpoints, blade direction, plane
        tolerance).
        Changes nothing (after_tear keeps the history)."""
        buf, count = self._history.get(step.stroke, (None, 0))
        buf = np.zeros((HISTORY_STEPS, kernels.HISTORY_COLUMNS)) if buf is None else buf.copy()
        return buf[: self._push_history(buf, count, step)]

    def _push_history(self, buf: np.ndarray, count: int, step: StepResult) -> int:
        if step.quad is None:  # a step from elsewhere: its plane alone
            buf[0, :4], buf[0, 4:] = step.plane, 0.0
            buf[0, 13] = step.plane_tol
            return 1
        return kernels.push_history(buf, count, step.plane, step.quad, step.plane_tol)

    def after_tear(self, step: StepResult) -> None:
        """Update the particle map for one applied tear step (a :class:`StepResult` of the tear engine).

        New vertices join the particles of the vertices they were made from (the root face's corners, with the
        record's barycentric weights); a new vertex's rest position is where it is less its particles' blended
        displacement, the same as that blend of its parents' rest positions. Every particle around the torn
        faces with members on both sides of the cut then keeps its larger side: a smaller side of a quarter or
        more becomes a new particle (it splits in two, as in the seed), a smaller fringe leaves it (a member
        left with no particle takes a new one); members on the cut plane itself (a slit's closed ends) stay
        in both. The side of a member: the stroke's recent step whose blade passed nearest it gives the cut;
        a lip vertex of the stroke is on the side its fan faces, any other on the side of that step's plane
        (within the plane tolerance that step was planned with, its ``plane_tol``: on the plane). A vertex no
        live face references leaves its particles, and a particle left with no vertices retires. Coupling pairs
        of the changed particles are rebuilt."""
        record = step.record
        m = self.mesh
        entry = self._history.get(step.stroke)
        if entry is None:
            if len(self._history) >= 64:  # strokes long over: forget the oldest
                self._history.pop(next(iter(self._history)))
            entry = (np.zeros((HISTORY_STEPS, kernels.HISTORY_COLUMNS)), 0)
        buf, count = entry
        count = self._push_history(buf, count, step)
        self._history[step.stroke] = (buf, count)
        hist = buf[:count]
        old_count = int(record.vertex_ids.min()) if len(record.vertex_ids) else m.vertex_count
        if m.vertex_capacity > len(self.rest_v):
            self._grow_vertices(m.vertex_capacity)
        if len(record.vertex_ids):
            self.ref[record.vertex_ids] = 0
        if 2 * self.p_high > len(self.p_rest):
            self._alloc_particles(4 * self.p_high)
        if self._widest >= self.vm_part.shape[1] - 1:
            self._grow_columns()
        if self._info[3] + len(record.vertex_ids) + 1 > self._plist.shape[1]:
            self._build_lists(2 * self._plist.shape[1])
        high = kernels.tear_update(
            old_count, m.vertex_count, record.vertex_ids, record.face_vert, record.face_bary, step.root_corners,
            step.removed_corners, hist, step.stroke, step.lip_slots, step.lip_dirs, self.rest_v,
            m.vertex_pos, self.ref, self.vm_part, self.vm_n, self.vm_raw, self.vm_w, self.p_rest, self.p_pos,
            self.p_vel, self.p_mark, self.p_count, self.p_alive, self.p_high, self._affected, self.lip_dir,
            self.lip_stroke, self._touched, self._plist, self._plen, self._vstamp, self._info)
        assert high >= 0, "particle capacity was ensured above"
        self.p_high = high
        self._widest = max(self._widest, int(self._info[1]))
        self._rebuild_pairs(self._affected, self._touched[: self._info[0]])
        self._affected[: high] = False
