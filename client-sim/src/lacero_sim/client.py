"""A thin Lacero client over Zenoh: join, snapshot, poses out, deltas and frames in. What a headset does.

The delta callback only enqueues (and then calls ``on_update``, if set, so a caller can apply at once what is
queued; a slow callback would stall the Zenoh session); the caller drains the queue.
"""

from __future__ import annotations

import logging
import queue
import time

import zenoh

from lacero_protocol import keys
from lacero_protocol.messages import (Control, Delta, Error, Frame, Join, Joined, Message, Pose,
                                      ProtocolError, Snapshot, SnapshotRequest, decode)

log = logging.getLogger("lacero.sim")


class ServerError(RuntimeError):
    def __init__(self, error: Error):
        super().__init__(f"{error.code}: {error.message}")
        self.error = error


class LaceroClient:
    def __init__(self, zsession: zenoh.Session, session_id: str, client_id: str, watch_others: bool = False):
        self.z = zsession
        self.session_id = keys.check_id(session_id, "session id")
        self.client_id = keys.check_id(client_id, "client id")
        self.bytes_up = 0
        self.bytes_down = 0
        self.pose_seq = 0  # the last pose number given out: a client's pose numbers increase (PROTOCOL.md)
        self.deltas: queue.Queue = queue.Queue()
        #: called (no arguments) on the Zenoh callback thread after each update is queued
        self.on_update = None
        self.others: queue.Queue = queue.Queue(maxsize=10_000)
        self._pose_pub = self.z.declare_publisher(keys.pose(session_id, client_id),
                                                  congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        self._delta_sub = self.z.declare_subscriber(keys.delta(session_id), self._on_delta)
        # other clients' tool poses (a trainee watching the instructor's scalpel); off unless asked for, since
        # the subscription also brings back this client's own poses
        self._pose_sub = (self.z.declare_subscriber(keys.poses(session_id), self._on_pose)
                          if watch_others else None)

    def _on_delta(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        self.deltas.put((time.perf_counter(), data))
        if self.on_update is not None:
            try:
                self.on_update()
            except Exception:  # a bug in the handler must not break the subscription
                log.exception("update handler failed")

    def _on_pose(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr).endswith("/" + self.client_id):
            return
        try:
            self.others.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            pass

    def request(self, key: str, msg: Message, timeout: float = 5.0) -> Message | None:
        """One query; the decoded reply, or None when nobody answered in time."""
        payload = msg.encode()
        self.bytes_up += len(payload)
        for reply in self.z.get(key, payload=payload, timeout=timeout):
            if reply.ok is None:
                continue
            data = reply.ok.payload.to_bytes()
            self.bytes_down += len(data)
            reply_msg = decode(data, max_bytes=1 << 30)
            if isinstance(reply_msg, Error):
                raise ServerError(reply_msg)
            return reply_msg
        return None

    def join(self, mesh: str | None, width: float, blade_length: float, wait: float = 30.0,
             d: float | None = None) -> Joined:
        """Create or join the session, retrying for up to ``wait`` seconds while no server answers."""
        deadline = time.monotonic() + wait
        msg = Join(self.client_id, mesh, width, blade_length, d)
        size = len(msg.encode())
        while True:
            reply = self.request(keys.join(self.session_id), msg, timeout=min(2.0, max(0.1, wait)))
            if isinstance(reply, Joined):
                return reply
            if reply is not None:
                raise ProtocolError(f"join answered with {reply.KIND!r}")
            self.bytes_up -= size  # unanswered: with no server up yet, Zenoh sent it nowhere
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no Lacero server answered a join for session {self.session_id!r} "
                                   f"within {wait:g} s")
            time.sleep(0.2)

    def snapshot(self) -> Snapshot:
        reply = self.request(keys.snapshot(self.session_id), SnapshotRequest(self.client_id), timeout=10.0)
        if not isinstance(reply, Snapshot):
            raise TimeoutError("no snapshot reply")
        return reply

    def control(self, op: str, transform=None, **fields) -> Message:
        """A control op (PROTOCOL.md); its reply: ``ack``, or ``physics`` / ``particles`` for those ops."""
        reply = self.request(keys.control(self.session_id), Control(self.client_id, op, transform, **fields))
        if reply is None:
            raise TimeoutError(f"no reply to control {op!r}")
        return reply

    def next_pose_seq(self) -> int:
        """The number of this client's next pose, after every one given out before (one replay after another)."""
        self.pose_seq += 1
        return self.pose_seq

    def send_pose(self, pose: Pose) -> None:
        data = pose.encode()
        self.bytes_up += len(data)
        self._pose_pub.put(data)

    def decode_update(self, data: bytes) -> Delta | Frame:
        """One message of the session's update stream: a delta (a tear, a reset) or a frame (soft-body motion)."""
        self.bytes_down += len(data)
        msg = decode(data, max_bytes=1 << 30)
        if not isinstance(msg, (Delta, Frame)):
            raise ProtocolError(f"a {msg.KIND!r} message on the update stream", "unexpected_kind")
        return msg

    def close(self) -> None:
        for decl in (self._pose_pub, self._delta_sub, self._pose_sub):
            if decl is None:
                continue
            try:
                decl.undeclare()
            except Exception:
                pass
