"""Replay a recorded gesture against a server, mirror every update, and measure.

The replay joins (or creates) the session, fetches the snapshot, sends each sample as a pose at its recorded
time (scaled by ``speed``), applies every delta and frame to a local :class:`Mirror` and checks its digest.
On a sequence gap it fetches a fresh snapshot and carries on. Latency is from a scalpel pose being sent to
its delta being applied, on this client's clock. Grabber and probe poses act through the soft body, whose
motion arrives in frames; after the last sample the replay waits for the tissue to come to rest (the frames
to stop) so the mirror ends on the server's resting state.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field

from lacero_protocol.gesture import Gesture
from lacero_protocol.messages import Delta, Frame, Pose, ProtocolError
from lacero_protocol.mirror import Mirror

from .client import LaceroClient


def nearest_rank(values, pct: float) -> float:
    if not values:
        return 0.0
    s = sorted(values)
    return float(s[max(1, math.ceil(pct / 100.0 * len(s))) - 1])


@dataclass
class ReplayStats:
    deltas: int = 0
    frames: int = 0
    frame_bytes: list = field(default_factory=list)
    mismatches: int = 0
    gaps: int = 0
    resyncs: int = 0
    duplicates: int = 0
    latency_ms: list = field(default_factory=list)
    arrival_ms: list = field(default_factory=list)  # pose sent -> delta received by the zenoh callback
    server_ms: list = field(default_factory=list)  # the server's own time, as the delta reports it
    answered: set = field(default_factory=set)
    last_resync: float = -1.0  # perf_counter of the last snapshot fetched to recover


class Replayer:
    """Applies a session's updates to a mirror and keeps the figures.

    Updates are applied as they arrive, on the Zenoh callback thread (latency is measured to the apply), unless
    the main thread is applying already or a snapshot must be fetched first: a callback must not wait on a
    query, so a gap or a mismatch is left to :meth:`drain`, which the main thread calls. Everything is applied
    under one lock, in arrival order."""

    def __init__(self, client: LaceroClient, mirror: Mirror):
        self.client = client
        self.mirror = mirror
        self.stats = ReplayStats()
        self.sent: dict[int, float] = {}
        self.last_update = time.perf_counter()
        self._lock = threading.Lock()
        self._arrived = threading.Event()
        self._resync_due = False
        self._held = None  # the update that showed a gap, applied after the snapshot
        self._updates = 0  # updates taken off the queue
        client.on_update = self._on_arrival

    def detach(self) -> None:
        """Stop applying on arrival: later updates wait in the client's queue (for :meth:`drain`, or others)."""
        if self.client.on_update == self._on_arrival:
            self.client.on_update = None

    def _on_arrival(self) -> None:
        if not self._resync_due and self._lock.acquire(blocking=False):
            try:
                self._apply_queued(in_callback=True)
            finally:
                self._lock.release()
        self._arrived.set()

    def drain(self, block_until: float | None = None) -> None:
        """Apply every queued update, and any recovery the callback left (waiting until ``block_until`` for
        more, if given, or until an update completes the answers to every pose sent)."""
        seen = self._updates
        while True:
            with self._lock:
                self._arrived.clear()
                if self._resync_due:
                    self._resync_due = False
                    held, self._held = self._held, None
                    if held is not None:
                        self._apply(*held)  # counts the gap and fetches the snapshot
                    else:
                        self._resync()
                self._apply_queued()
            if block_until is None or (self._updates > seen and self.all_answered()):
                return
            timeout = block_until - time.perf_counter()
            if timeout <= 0:
                return
            self._arrived.wait(timeout)

    def _apply_queued(self, in_callback: bool = False) -> None:
        q = self.client.deltas
        while not self._resync_due:
            try:
                arrived, data = q.get_nowait()
            except queue.Empty:
                return
            self._apply(data, arrived, in_callback)

    def _apply(self, data: bytes, arrived: float, in_callback: bool = False) -> None:
        self._updates += 1
        self.last_update = arrived
        try:
            delta = self.client.decode_update(data)
        except ProtocolError:
            self.stats.mismatches += 1
            return
        m = self.mirror
        if delta.seq <= m.seq:
            self.stats.duplicates += 1
            return
        if delta.prev != m.seq:
            if in_callback:
                self.client.bytes_down -= len(data)  # counted again when drain applies it
                self._held, self._resync_due = (data, arrived), True
                return
            self.stats.gaps += 1
            self._resync()
            if delta.seq <= self.mirror.seq or delta.prev != self.mirror.seq:
                return
        try:
            ok = self.mirror.apply(delta)
        except ProtocolError:  # it does not fit this mirror (nothing was changed): the mirror is wrong
            ok = False
        now = time.perf_counter()
        if isinstance(delta, Frame):
            self.stats.frames += 1
            self.stats.frame_bytes.append(len(data))
        else:
            self.stats.deltas += 1
            self._answered(delta, now, arrived)
        if not ok:  # the mirror is wrong: count it, and start again from a snapshot
            self.stats.mismatches += 1
            if in_callback:
                self._resync_due = True
            else:
                self._resync()

    def _answered(self, delta: Delta, now: float, arrived: float) -> None:
        if delta.client == self.client.client_id and delta.pose_seq in self.sent:
            if delta.pose_seq not in self.stats.answered:
                self.stats.answered.add(delta.pose_seq)
                self.stats.latency_ms.append((now - self.sent[delta.pose_seq]) * 1e3)
                self.stats.arrival_ms.append((arrived - self.sent[delta.pose_seq]) * 1e3)
                self.stats.server_ms.append(delta.server_us / 1e3)

    def _resync(self) -> None:
        self.stats.resyncs += 1
        self.stats.last_resync = time.perf_counter()
        snap = self.client.snapshot()
        self.mirror = Mirror(snap)

    def covered(self) -> set:
        """Poses without their own delta whose effect a recovery snapshot brought in (sent before it)."""
        t = self.stats.last_resync
        return {s for s, sent in self.sent.items() if s not in self.stats.answered and sent < t}

    def all_answered(self) -> bool:
        return len(self.stats.answered) + len(self.covered()) >= len(self.sent)


def _percentiles(values) -> dict:
    """Nearest-rank p50 and p99 in ms, rounded to the microsecond; None for both when there are no values."""
    if not values:
        return {"p50": None, "p99": None}
    return {"p50": round(nearest_rank(values, 50), 3), "p99": round(nearest_rank(values, 99), 3)}


def replay(client: LaceroClient, gesture: Gesture, mirror: Mirror, speed: float = 1.0,
           answer_timeout: float = 10.0, settle_timeout: float = 10.0, quiet: float = 0.5) -> tuple[Replayer, dict]:
    """Send the gesture's samples at their recorded times; return the replayer and the report.

    After the last sample, wait until every scalpel pose is answered, then until no update has come for
    ``quiet`` seconds (the soft body is at rest), at most ``settle_timeout`` seconds."""
    r = Replayer(client, mirror)
    try:
        t0 = time.perf_counter()
        start_t = gesture.samples[0].t if gesture.samples else 0.0
        for s in gesture.samples:
            seq = client.next_pose_seq()
            due = t0 + (s.t - start_t) / speed
            r.drain(block_until=None)
            while (wait := due - time.perf_counter()) > 0:
                r.drain(block_until=time.perf_counter() + min(wait, 0.002))
            radius = s.radius or gesture.tool.radius or 0.0
            pose = Pose(client.client_id, seq, time.time(), s.tool, s.p, s.q, s.active, radius)
            if s.active and s.tool == "scalpel":
                r.sent[seq] = time.perf_counter()
            client.send_pose(pose)
        deadline = time.perf_counter() + answer_timeout
        while not r.all_answered() and time.perf_counter() < deadline:
            r.drain(block_until=min(deadline, time.perf_counter() + 0.05))
        deadline = time.perf_counter() + settle_timeout
        moves = r.stats.frames > 0 or any(s.tool != "scalpel" for s in gesture.samples)
        while moves and time.perf_counter() - r.last_update < quiet and time.perf_counter() < deadline:
            r.drain(block_until=min(deadline, time.perf_counter() + 0.05))
        came_to_rest = (time.perf_counter() - r.last_update >= quiet) if moves else None
    finally:
        r.detach()
    r.drain()
    st = r.stats
    recovered = len(r.covered())
    unanswered = len(r.sent) - len(st.answered) - recovered
    lat = st.latency_ms
    report = {
        "session": client.session_id,
        "client": client.client_id,
        "poses": len(gesture.samples),
        "active_poses": len(r.sent),  # active scalpel poses: each is answered by one delta
        "tool_poses": sum(1 for s in gesture.samples if s.active and s.tool != "scalpel"),
        "deltas": st.deltas,
        "frames": st.frames,
        "frame_bytes": {"mean": round(sum(st.frame_bytes) / len(st.frame_bytes)) if st.frame_bytes else 0,
                        "max": max(st.frame_bytes) if st.frame_bytes else 0,
                        "last": st.frame_bytes[-1] if st.frame_bytes else 0},
        "came_to_rest": came_to_rest,  # no update for `quiet` s after the gesture (None: nothing moved it)
        # (null when no scalpel pose was answered: there was no latency to measure)
        "latency_ms": {**_percentiles(lat), "max": round(max(lat), 3) if lat else None},
        "arrival_ms": _percentiles(st.arrival_ms),
        "server_ms": _percentiles(st.server_ms),
        "bytes_up": client.bytes_up,
        "bytes_down": client.bytes_down,
        "mismatches": st.mismatches,
        "missing": st.gaps + unanswered,
        "gaps": st.gaps,
        "unanswered": unanswered,
        "recovered": recovered,
        "resyncs": st.resyncs,
        "duplicates": st.duplicates,
        "seq": r.mirror.seq,
        "version": r.mirror.version,
        "vertices": r.mirror.vertex_count,
        "faces": int(r.mirror.face_alive.sum()),
        "digest": f"{r.mirror.digest:016x}",
        "digest_full_check": r.mirror.full_digest() == r.mirror.digest,
    }
    return r, report


def failed(report: dict) -> bool:
    """Whether the run must exit non-zero: a digest mismatch (even one a snapshot then repaired), a pose left
    unanswered (neither answered by its delta nor covered by a recovery snapshot, so an unrecovered gap counts
    here), or a mirror that does not check out at the end. A gap that a snapshot repaired is not a failure."""
    return report["mismatches"] > 0 or report["unanswered"] > 0 or not report["digest_full_check"]
