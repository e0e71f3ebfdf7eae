"""One tissue session: its mesh, tear engine and soft body, its published digest, and its own worker thread.

Zenoh callbacks only put work on the session's queue; the worker tears, turns the change record into the
delta, updates the digest from the record alone (O(delta), with numba twins of the protocol's digest) and
publishes the delta at once. While the soft body moves, the same worker steps it at the session's rate and
publishes a frame of the vertices that moved; at rest it sleeps and sends nothing. Snapshots are served by
the same worker, so a snapshot is always current at the sequence number it names.

What a client renders is ``sent32``: every vertex slot as last sent (float32, dequantised for frames) and the
live faces. The digest covers exactly that, so the server proves its own state to every mirror.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from lacero_protocol import digest as dg
from lacero_protocol.messages import IDENTITY, Animation, Delta, Error, Frame, Particles, Physics, Pose, Snapshot

from ..mesh.tissue import TissueMesh
from ..softbody.body import PhysicsParams, SoftBody
from ..softbody.particles import check_range
from ..tear.blade import blade_segment
from ..tear.engine import BladeSample, TearEngine
from .digest import change_total, face_total, vertex_total
from .frames import FrameEncoder

log = logging.getLogger(__name__)

_EMPTY_U4 = np.zeros(0, np.uint32)
_EMPTY_U4x3 = np.zeros((0, 3), np.uint32)
_EMPTY_F4x3 = np.zeros((0, 3), np.float32)


def _quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


def _quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def check_transform(values) -> np.ndarray:
    """A 4x4 row-major rigid transform (mesh to world) from 16 numbers; ValueError if it is not rigid."""
    m = np.asarray(values, np.float64).reshape(4, 4)
    r = m[:3, :3]
    if not np.allclose(m[3], [0, 0, 0, 1]) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(r) <= 0:
        raise ValueError("transform must be a rigid (rotation + translation) 4x4 matrix, row-major, "
                         "last row 0 0 0 1")
    return m


class CapError(ValueError):
    """A session holds as many of something as it may."""


@dataclass
class SessionLimits:
    max_vertices: int = 500_000
    max_pose_distance: float = 10.0  # in tissue sizes
    max_colliders: int = 16


#: default grabber reach and probe radius, as fractions of the tissue's largest extent
GRAB_REACH_FRACTION = 0.05
PROBE_RADIUS_FRACTION = 0.05
#: how long the worker lets a published delta travel before it updates the particle map for the tear (s)
AFTER_TEAR_DELAY = 0.001
#: the soft body sleeps after this many steps slower than SLEEP_SPEED_FRACTION extents per second
SLEEP_STEPS = 10
SLEEP_SPEED_FRACTION = 1e-3


class Session:
    def __init__(self, session_id: str, make_mesh: Callable[[], TissueMesh], width: float, blade_length: float,
                 publish: Callable[[bytes], None], limits: SessionLimits, physics: PhysicsParams | None = None,
                 skin=None):
        self.id = session_id
        self._make_mesh = make_mesh
        self._skin = skin  # (SkinnedModel, placement) of a skinned model, or None
        self.width = width
        self.blade_length = blade_length
        self._publish = publish
        self.limits = limits
        self.physics = (physics or PhysicsParams()).checked()
        self.colliders: dict[str, tuple[np.ndarray, float]] = {}  # name -> (centre, mesh frame; radius)
        self.transform = np.array(IDENTITY).reshape(4, 4)
        self._inverse = np.eye(4)
        self._qinv = np.array([0.0, 0.0, 0.0, 1.0])
        self._identity = True
        self.clients: set[str] = set()
        self.blades: dict[str, float] = {}
        self.pose_seqs: dict[str, int] = {}  # each joined client's last pose seq (-1 until its first pose)
        self.last_activity = time.monotonic()
        self.seq = 0
        self._next_tick = time.perf_counter()
        self._build()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=f"session-{session_id}", daemon=True)
        self._thread.start()

    # -- state ---------------------------------------------------------------------------------------------

    def _build(self) -> None:
        self.mesh = self._make_mesh()
        self.engine = TearEngine(self.mesh, width=self.width)
        lo = self.mesh.vertex_pos[: self.mesh.vertex_count].min(axis=0)
        hi = self.mesh.vertex_pos[: self.mesh.vertex_count].max(axis=0)
        self._centre, self._half, self._size = (lo + hi) / 2, (hi - lo) / 2, float((hi - lo).max())
        self._box = (self._centre.tolist(), self._half.tolist())
        self.soft = SoftBody(self.mesh, self.physics)
        self.physics = self.soft.params  # with d resolved for this tissue
        self.skinned = None
        if self._skin is not None:
            from ..skin.animated import SkinnedTissue
            self.skinned = SkinnedTissue(self._skin[0], self.mesh, self._skin[1])
        self.frames = FrameEncoder(lo, hi, self.mesh.vertex_pos[: self.mesh.vertex_count])
        self.grabbers: dict[str, np.ndarray] = {}  # client -> tool position (mesh frame) while it holds
        self.probes: dict[str, tuple[np.ndarray, float]] = {}  # client -> (centre, radius) while active
        self.torn = False
        self.awake = False
        self._pose_pending = False
        self._after_tear = None  # the last tear's StepResult, until the particle map has taken it in
        self._slow_steps = 0
        self.digest = self._full_digest()

    def _full_digest(self) -> int:
        faces = self.mesh.alive_faces()
        return dg.add(vertex_total(np.arange(self.mesh.vertex_count), self.positions32()),
                      face_total(faces, self.mesh.face_vert[faces]))

    def positions32(self) -> np.ndarray:
        """Every vertex slot as the clients have it (as last sent)."""
        return self.frames.sent32[: self.mesh.vertex_count]

    def corner_rows(self, faces: np.ndarray) -> dict:
        """Per-face rows of the corner attributes a client draws with (UVs, normals), when the tissue has them."""
        out = {}
        for name, key, cols in (("uv", "face_uv", 6), ("normal", "face_normal", 9)):
            arr = self.mesh.corner_attr.get(name)
            if arr is not None:
                out[key] = arr[faces].reshape(len(faces), cols).astype(np.float32)
        return out

    def snapshot(self) -> Snapshot:
        faces = self.mesh.alive_faces()
        return Snapshot(self.id, self.seq, self.mesh.version, self.positions32(), faces.astype(np.uint32),
                        self.mesh.face_vert[faces].astype(np.uint32), self.digest, tuple(self.transform.ravel()),
                        **self.corner_rows(faces))

    @property
    def face_count(self) -> int:
        return self.mesh.face_count

    # -- the worker ----------------------------------------------------------------------------------------

    def submit(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on this session's worker, after everything submitted before it."""
        self._queue.put(fn)

    def heard_from(self, client: str) -> None:
        """A message of ``client`` arrived (called where it arrives, before it waits in the queue): if it is one
        of this session's clients, the session is not idle, whatever becomes of the message (a pose out of
        reach, say). A client that has not joined keeps no session alive."""
        if client in self.clients:
            self.last_activity = time.monotonic()

    def stop(self) -> None:
        self._queue.put(None)

    def join_worker(self, timeout: float = 5.0) -> None:
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            timeout = max(0.0, self._next_tick - time.perf_counter()) if self.awake else None
            if self._after_tear is not None:
                timeout = AFTER_TEAR_DELAY if timeout is None else min(timeout, AFTER_TEAR_DELAY)
            try:
                fn = self._queue.get(timeout=timeout)
            except queue.Empty:
                fn = self._tick if self.awake and time.perf_counter() >= self._next_tick else None
                if fn is None:
                    self._finish_tear()
                    continue
            if fn is None:
                return
            try:
                self._finish_tear()  # every operation sees the particle map of the torn tissue
                fn()
                if self.awake and fn is not self._tick and time.perf_counter() >= self._next_tick:
                    self._tick()  # a busy queue must not starve the physics
            except Exception:  # a bug must not kill the session's worker
                log.exception("session %s: work item failed", self.id)

    # -- physics (run on the worker) ------------------------------------------------------------------------

    def wake(self) -> None:
        if not self.awake:
            self.awake = True
            self._slow_steps = 0
            self._next_tick = time.perf_counter()

    def _spheres(self) -> np.ndarray:
        rows = [(*c, r) for c, r in self.probes.values()] + [(*c, r) for c, r in self.colliders.values()]
        return np.array(rows, np.float64).reshape(-1, 4)

    def _tick(self) -> None:
        """One physics step, its frame, and sleep once everything has come to rest."""
        self._finish_tear()
        dt = 1.0 / self.physics.rate
        now = time.perf_counter()
        self._next_tick += dt
        if self._next_tick < now - 2 * dt:  # fell behind (a long tear, a busy machine): do not catch up
            self._next_tick = now + dt
        soft = self.soft
        playing = self.skinned is not None and self.skinned.state.playing
        if playing or self._pose_pending:
            if playing:
                self.skinned.advance(dt)
            soft.follow_rest(self.skinned.pose_at(self.skinned.state.time))
            self._pose_pending = False
        vmax = soft.step(dt, self.grabbers, self._spheres())
        # how far any vertex may be from where its faces were entered in the tear engine's grid: the soft
        # body's displacements and the animation's, twice (faces entered since the rebuild moved too)
        drift = soft.drift + (self.skinned.drift if self.skinned is not None else 0.0)
        self.engine.grid_slack = 2.0 * drift
        if drift > 0.5 * self.engine.grid.cell and (self.skinned is None or self.engine.tearing):
            # re-index now, between poses, so tear steps search a tight box; an animated tissue nobody is
            # cutting is re-indexed only when a cut begins
            self._rebuild_grid()
        self._send_frame()
        if self.grabbers or self.probes or playing or vmax > SLEEP_SPEED_FRACTION * self._size:
            self._slow_steps = 0
            return
        self._slow_steps += 1
        if self._slow_steps >= SLEEP_STEPS:
            if not self.colliders:  # nothing else holds it: its equilibrium is the rest shape itself
                soft.settle(1e-3 * self._size, SLEEP_SPEED_FRACTION * self._size)
            self._send_frame(final=True)  # what is left below the frame threshold, so mirrors end exact
            self.awake = False

    def _rebuild_grid(self) -> None:
        self.engine.rebuild_grid()
        self.soft.mark_grid()
        if self.skinned is not None:
            self.skinned.mark_grid()

    def _send_frame(self, final: bool = False) -> None:
        m = self.mesh
        out = self.frames.encode(m.vertex_count, m.vertex_pos, self.soft.ref, final)
        if out is None:
            return
        ids, mask, q, exact_ids, exact_pos, change = out
        self.digest = dg.add(self.digest, change)
        frame = Frame(self.id, self.seq + 1, self.seq, m.version, self.soft.time, self.frames.origin,
                      self.frames.step, ids, mask, q, exact_ids, exact_pos, self.digest)
        self.seq = frame.seq
        self._publish(frame.encode())

    # -- operations (run on the worker) -----------------------------------------------------------------------

    def set_transform(self, values) -> None:
        m = check_transform(values)
        self.transform = m
        self._inverse = np.linalg.inv(m)
        self._qinv = _quat_from_matrix(self._inverse[:3, :3])
        self._identity = bool(np.array_equal(m, np.eye(4)))

    def admit(self, client: str, blade_length: float | None = None) -> None:
        """Let a client tear and steer tools (a join): its scalpel's blade length, and its pose numbers afresh."""
        self.clients.add(client)
        self.blades[client] = self.blade_length if blade_length is None else blade_length
        self.pose_seqs[client] = -1
        self.last_activity = time.monotonic()

    def dismiss(self, client: str) -> None:
        """A client leaves: its stroke ends, its grabber or probe lets go (it could send no pose to release
        them), and its later poses are refused until it joins again."""
        self.clients.discard(client)
        self.pose_seqs.pop(client, None)
        self.engine.end_stroke(client)
        if self._let_go(client):
            self.wake()  # the tissue springs back

    def _let_go(self, client: str) -> bool:
        """Release whatever grabber or probe ``client`` holds; whether it held one."""
        held = self.grabbers.pop(client, None) is not None
        held = self.probes.pop(client, None) is not None or held
        self.soft.release(client)
        return held

    def handle_pose(self, pose: Pose, received: float | None = None) -> Error | None:
        """Tear for one pose and publish its delta (active poses only). Returns an error, or None.

        ``received`` (time.perf_counter() when the pose arrived) lets the delta say how long the server
        took, for latency dashboards."""
        self._finish_tear()
        if pose.client not in self.clients:
            return Error("not_joined", f"pose {pose.seq} of {pose.client}, which has not joined session {self.id} "
                         "(or has left it)", f"pose/{pose.seq}")
        last = self.pose_seqs[pose.client]
        if pose.seq <= last:
            return Error("bad_pose", f"pose {pose.seq} of {pose.client} does not follow its pose {last} (pose seq "
                         "numbers increase)", f"pose/{pose.seq}")
        self._received = received
        # the tip in mesh space, as floats (numpy's call overhead would cost more on a 3-vector)
        if self._identity:
            p_mesh = pose.p
        else:
            p_mesh = tuple((self._inverse[:3, :3] @ np.asarray(pose.p) + self._inverse[:3, 3]).tolist())
        outside = [max(abs(x - c) - h, 0.0) for x, c, h in zip(p_mesh, self._box[0], self._box[1])]
        if math.hypot(*outside) > self.limits.max_pose_distance * self._size:
            return Error("bad_pose", f"pose {pose.seq} of {pose.client} is more than "
                         f"{self.limits.max_pose_distance:g} tissue sizes from the tissue", f"pose/{pose.seq}")
        if pose.tool not in Pose.TOOLS:
            return Error("unknown_tool", f"tool {pose.tool!r} is not one of {', '.join(Pose.TOOLS)}",
                         f"pose/{pose.seq}")
        if pose.radius > self.limits.max_pose_distance * self._size:
            # a probe or grabber that large would fling the tissue as far (and, near 1e308, to infinity)
            return Error("bad_pose", f"pose {pose.seq} of {pose.client} has a radius of {pose.radius:g} m, more than "
                         f"{self.limits.max_pose_distance:g} tissue sizes", f"pose/{pose.seq}")
        self.pose_seqs[pose.client] = pose.seq  # taken: a refused pose leaves everything as it was
        if pose.tool != "scalpel":
            self.engine.end_stroke(pose.client)
            self._tool_pose(pose, np.array(p_mesh))
            return None
        self._let_go(pose.client)
        if not pose.active:
            self.engine.end_stroke(pose.client)
            return None
        if self.mesh.vertex_count > self.limits.max_vertices:
            self.engine.end_stroke(pose.client)
            result = None
            err = Error("vertex_cap", f"session {self.id} reached its cap of {self.limits.max_vertices} "
                        "vertices; it tears no more", f"pose/{pose.seq}")
        else:
            q_mesh = pose.q if self._identity else _quat_mul(self._qinv, np.asarray(pose.q, np.float64))
            tip, end = blade_segment(p_mesh, q_mesh, self.blades.get(pose.client, self.blade_length))
            if self.engine.grid_slack > 4.0 * self.engine.grid.cell:
                # the tissue moved far (an animation, a long pull): index its faces where they are now, once,
                # just before it is torn (a walking model would otherwise be re-indexed every step)
                self._rebuild_grid()
            result = self.engine.step(BladeSample(tip, end, True), key=pose.client)
            err = None
        self._publish_delta(result, pose)
        if result is not None and not result.record.is_empty:
            self.torn = True
            self._after_tear = result
        return err

    def _finish_tear(self) -> None:
        """Update the particle map (and skin) for the last tear. It waits until the delta is on its way and the
        clients had a moment to apply it (the delta does not depend on it), or until the next piece of work."""
        result, self._after_tear = self._after_tear, None
        if result is not None:
            self.soft.after_tear(result)
            if self.skinned is not None:
                self.skinned.after_tear(result.record, result.root_corners)

    def _tool_pose(self, pose: Pose, p_mesh: np.ndarray) -> None:
        """A grabber holds the surface point nearest its first active pose and drags it; a probe is a sphere
        that pushes the surface. Both act through the physics, so their effect arrives in frames."""
        client = pose.client
        if pose.tool == "grabber":
            self.probes.pop(client, None)
            if not pose.active:
                if self.grabbers.pop(client, None) is not None:
                    self.soft.release(client)
                    self.wake()  # let go: the tissue springs back
                return
            if client not in self.soft.grabs:
                reach = pose.radius or GRAB_REACH_FRACTION * self._size
                if self.soft.grab(client, p_mesh, reach) < 0:
                    return  # nothing within reach: a grab in the air holds nothing
            self.grabbers[client] = p_mesh
        else:
            if self.grabbers.pop(client, None) is not None:
                self.soft.release(client)
            if not pose.active:
                self.probes.pop(client, None)
            else:
                self.probes[client] = (p_mesh, pose.radius or PROBE_RADIUS_FRACTION * self._size)
        self.wake()

    def _publish_delta(self, result, pose: Pose) -> None:
        """The delta of one tear step (``result`` None or empty: an empty delta) with the digest after it.
        Slot arrays go as they are (int32, all >= 0): the encoder writes them as uint32."""
        record = result.record if result is not None else None
        if record is None or record.is_empty:
            fields = dict(vertex_ids=_EMPTY_U4, vertex_pos=_EMPTY_F4x3, face_removed=_EMPTY_U4,
                          face_ids=_EMPTY_U4, face_vert=_EMPTY_U4x3)
        else:
            pos32 = record.vertex_pos.astype(np.float32)
            self.frames.wrote(record.vertex_ids, pos32)
            fields = dict(vertex_ids=record.vertex_ids, vertex_pos=pos32, face_removed=record.face_removed,
                          face_ids=record.face_ids, face_vert=record.face_vert)
            fields.update(self.corner_rows(record.face_ids))
            self.digest = dg.add(self.digest, change_total(record.vertex_ids, pos32, record.face_ids,
                                                           record.face_vert, record.face_removed,
                                                           result.removed_corners))
        self._emit(fields, pose.client, pose.seq, pose.t)

    def _emit(self, fields: dict, client: str, pose_seq: int, pose_t: float, moved_ids=_EMPTY_U4,
              moved_pos=_EMPTY_F4x3) -> None:
        received = getattr(self, "_received", None)
        server_us = int((time.perf_counter() - received) * 1e6) if received is not None else 0
        data = Delta.encode_fields(session=self.id, seq=self.seq + 1, prev=self.seq, version=self.mesh.version,
                                   moved_ids=moved_ids, moved_pos=moved_pos, digest=self.digest, client=client,
                                   pose_seq=pose_seq, pose_t=pose_t, server_us=server_us, **fields)
        self.seq += 1
        self._publish(data)

    def reset(self, client: str) -> None:
        """Back to the initial tissue (at rest, tools let go, colliders kept), published as one delta that
        replaces every face.

        Vertex slots are never taken back (a client's mirror keeps them), so the fresh mesh keeps the old
        slots beyond its own vertices as unreferenced ones and new vertices go after them."""
        old_mesh = self.mesh
        old_count, old_version = old_mesh.vertex_count, old_mesh.version
        live = old_mesh.alive_faces().astype(np.uint32)
        old_pos32 = self.positions32().copy()
        self._build()
        mesh = self.mesh
        n = mesh.vertex_count
        if old_count > n:
            if old_count > mesh.vertex_capacity:
                mesh._grow_vertices(old_count)
            mesh.vertex_pos[n:old_count] = old_mesh.vertex_pos[n:old_count]
            mesh.vertex_count = old_count
            self.frames.wrote(np.arange(n, old_count), old_pos32[n:old_count])
        mesh.version = old_version + 1
        pos32 = self.positions32()
        changed = np.flatnonzero((old_pos32[: len(pos32)] != pos32[: len(old_pos32)]).any(axis=1))
        faces = mesh.alive_faces()
        self.digest = self._full_digest()
        self._received = None
        fields = dict(vertex_ids=_EMPTY_U4, vertex_pos=_EMPTY_F4x3, face_removed=live,
                      face_ids=faces.astype(np.uint32), face_vert=mesh.face_vert[faces].astype(np.uint32),
                      **self.corner_rows(faces))
        self._emit(fields, client, 0, 0.0, moved_ids=changed.astype(np.uint32), moved_pos=pos32[changed])
        if self.colliders:
            self.wake()

    # -- soft-body controls (run on the worker) --------------------------------------------------------------

    def physics_reply(self) -> Physics:
        p = self.physics
        return Physics(self.id, p.stiffness, p.damping, p.coupling, p.d, p.rate, self.soft.particle_count,
                       len(self.colliders), self.seq)

    def set_physics(self, client: str, **changes) -> Physics:
        """Change soft-body parameters; ValueError (nothing changed) names a bad one. A new particle range d
        rebuilds the decomposition, which is only defined on an untorn tissue: after a tear, reset first."""
        changes = {k: float(v) for k, v in changes.items() if v is not None}
        new = replace(self.physics, **changes).checked()
        if "d" in changes and changes["d"] != self.physics.d:
            if self.torn:
                raise ValueError("d can only change on an untorn tissue (reset the session first)")
            n = self.mesh.vertex_count
            check_range(self.soft.rest_v[:n], new.d)  # before anything changes
            self.physics = new
            self._rest_and_rebuild()
        else:
            self.physics = self.soft.set_params(**changes)
        self.wake()
        return self.physics_reply()

    def _rest_and_rebuild(self) -> None:
        """Put every vertex at its rest position (sent as a frame), then decompose afresh."""
        m = self.mesh
        n = m.vertex_count
        m.vertex_pos[:n] = self.soft.rest_v[:n]
        self._send_frame(final=True)
        self.soft.release_all()
        self.soft = SoftBody(m, self.physics)
        self.physics = self.soft.params
        self.grabbers.clear()
        self.engine.rebuild_grid()

    def place_collider(self, name: str, centre_world, radius: float) -> None:
        """Place (or move) a collider; CapError at the cap, ValueError (nothing changed) for a radius over
        ``max_pose_distance`` tissue sizes, which would fling the tissue that far (to infinity near 1e308)."""
        if name not in self.colliders and len(self.colliders) >= self.limits.max_colliders:
            raise CapError(f"session {self.id} holds its cap of {self.limits.max_colliders} colliders")
        if radius > self.limits.max_pose_distance * self._size:
            raise ValueError(f"collider {name!r} has a radius of {radius:g} m, more than "
                             f"{self.limits.max_pose_distance:g} tissue sizes")
        c = np.asarray(centre_world, np.float64)
        if not self._identity:
            c = self._inverse[:3, :3] @ c + self._inverse[:3, 3]
        self.colliders[name] = (c, float(radius))
        self.wake()

    def remove_collider(self, name: str) -> None:
        if self.colliders.pop(name, None) is None:
            raise KeyError(f"no collider {name!r} in session {self.id}")
        self.wake()

    # -- the clip player of a skinned model (run on the worker) --------------------------------------------------

    def animation_reply(self) -> Animation:
        sk = self.skinned
        st = sk.state
        names = sk.clip_names
        return Animation(self.id, names[st.clip] if names else "", "\n".join(names), st.time, sk.duration,
                         st.playing, st.loop, self.seq)

    def animate(self, op: str, clip: str | None = None, t: float | None = None, loop: bool | None = None):
        """``play`` (a clip by name, from its start if it is another one; ``loop``), ``pause`` or ``seek``
        (to ``t`` seconds, clamped to the clip). ValueError for a session without a skinned model or a clip
        it does not have."""
        sk = self.skinned
        if sk is None:
            raise ValueError(f"session {self.id} holds no skinned model: it has nothing to animate")
        st = sk.state
        if op == "play":
            if clip is not None:
                if clip not in sk.clip_names:
                    raise KeyError(f"no clip {clip!r}; the model has {', '.join(sk.clip_names) or 'none'}")
                k = sk.clip_names.index(clip)
                if k != st.clip:
                    st.clip, st.time = k, 0.0
            if not sk.clip_names:
                raise KeyError("the model has no clip to play")
            if loop is not None:
                st.loop = bool(loop)
            if not st.loop and st.time >= sk.duration:
                st.time = 0.0
            st.playing = True
        elif op == "pause":
            st.playing = False
        elif op == "seek":
            st.time = min(max(float(t), 0.0), sk.duration)
        self._pose_pending = True
        self.wake()
        return self.animation_reply()

    def particles_reply(self) -> Particles:
        a = self.soft.alive_particles()
        return Particles(self.id, self.seq, self.soft.p_pos[a].astype(np.float32),
                         self.soft.p_rest[a].astype(np.float32), self.soft.p_count[a].astype(np.uint32))
