"""Shared helpers for the end-to-end tests of the networked loop (tests/test_service.py).

Everything here is bounded: every wait has a timeout, every zenoh session is closed by a ``with`` block, and
a server is closed (``Server.close``) before its zenoh session.
"""

from __future__ import annotations

import json
import math
import queue
import socket
import threading
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import zenoh

from lacero_protocol import digest as dg
from lacero_protocol.messages import Error, Pose, decode
from lacero_protocol.mirror import Mirror
from lacero_server.service.server import Server, ServerConfig
from lacero_sim.client import LaceroClient
from lacero_sim.replay import Replayer

#: q = (sin 45 deg, 0, 0, cos 45 deg) turns the blade's +y into +z: upright through the slab's top at z = 0
UPRIGHT = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))
BLADE = 0.02
#: the built-in default tissue (a 40 x 27 x 4 cell slab)
DEFAULT_VERTICES = 2698
DEFAULT_FACES = 5392


# -- zenoh plumbing ----------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peer_config(listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


@contextmanager
def running_server(root: Path, **config):
    """An in-process server on a free loopback port: yields (server, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(peer_config(listen=[endpoint])) as zs:
        srv = Server(zs, ServerConfig(mesh_roots=[Path(root)], **config))
        try:
            yield srv, endpoint
        finally:
            live = list(srv.sessions.values())
            srv.close()
            for s in live:
                s.join_worker(2.0)


@contextmanager
def client_session(endpoint: str):
    """A client's own zenoh session, connected to ``endpoint``."""
    with zenoh.open(peer_config(connect=[endpoint])) as z:
        yield z


@contextmanager
def lacero_client(z: zenoh.Session, session_id: str, client_id: str):
    c = LaceroClient(z, session_id, client_id, watch_others=False)
    try:
        yield c
    finally:
        c.close()


def raw_query(z: zenoh.Session, key: str, payload: bytes, timeout: float = 5.0) -> list:
    """Every reply to one raw query, decoded (an ``err`` reply is kept as its raw bytes)."""
    out = []
    for reply in z.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            out.append(decode(reply.ok.payload.to_bytes(), max_bytes=1 << 30))
        else:
            out.append(("err", reply.err.payload.to_bytes()))
    return out


def raw_error(z: zenoh.Session, key: str, payload: bytes, timeout: float = 5.0) -> Error:
    """The one Error reply a raw query must get."""
    replies = raw_query(z, key, payload, timeout)
    assert len(replies) == 1, f"expected exactly one reply on {key}, got {replies!r}"
    assert isinstance(replies[0], Error), f"expected an Error reply on {key}, got {replies[0]!r}"
    return replies[0]


# -- the server side ---------------------------------------------------------------------------------------------


def wait_idle(session, timeout: float = 10.0) -> None:
    """Wait until the session's worker has run everything submitted so far."""
    done = threading.Event()
    session.submit(done.set)
    assert done.wait(timeout), f"session {session.id}'s worker did not go idle within {timeout} s"


def wait_for(predicate, timeout: float, what: str, step: float = 0.01):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(step)


def server_state(session):
    """(float32 positions of slots 0 .. vertex_count-1 as the clients have them, live face slots, their corners)
    of a session's mesh."""
    mesh = session.mesh
    pos = session.positions32().copy()
    ids = mesh.alive_faces()
    return pos, np.asarray(ids), np.asarray(mesh.face_vert[ids])


def mirror_state(mirror: Mirror):
    ids = np.flatnonzero(mirror.face_alive)
    return mirror.positions[: mirror.vertex_count], ids, mirror.face_vert[ids]


def assert_same_state(a, b, what: str = "") -> None:
    """Two (positions, face slots, face corners) triples equal bit for bit."""
    pa, ia, fa = a
    pb, ib, fb = b
    assert pa.shape == pb.shape, f"{what}: vertex slots {pa.shape[0]} != {pb.shape[0]}"
    assert pa.dtype == pb.dtype == np.float32
    # bit for bit (assert_array_equal would call -0.0 and 0.0 equal)
    np.testing.assert_array_equal(pa.view(np.uint32), pb.view(np.uint32), err_msg=f"{what}: positions")
    np.testing.assert_array_equal(np.asarray(ia, np.int64), np.asarray(ib, np.int64), err_msg=f"{what}: face slots")
    np.testing.assert_array_equal(np.asarray(fa, np.int64), np.asarray(fb, np.int64), err_msg=f"{what}: corners")


def assert_mirror_equals_server(mirror: Mirror, session) -> None:
    """The mirror holds exactly the server session's state: arrays bit for bit, seq, version and digest."""
    state = server_state(session)
    assert mirror.seq == session.seq
    assert mirror.version == session.mesh.version
    assert_same_state(mirror_state(mirror), state, f"mirror of {session.id} vs server")
    recomputed = dg.full_digest(*state)
    assert mirror.digest == session.digest == recomputed
    assert mirror.full_digest() == recomputed
    assert_same_corners(mirror, session)


def assert_same_corners(mirror: Mirror, session) -> None:
    """Per-corner UVs and normals of the live faces (not in the digest): the mirror's equal the server's, bit for
    bit, or neither side has them."""
    ids = session.mesh.alive_faces()
    rows = session.corner_rows(ids)
    for key in ("face_uv", "face_normal"):
        mine = getattr(mirror, key)
        if key not in rows:
            assert mine is None, f"the mirror has {key} the server does not have"
            continue
        assert mine is not None, f"the server has {key}, the mirror does not"
        np.testing.assert_array_equal(mine[ids].view(np.uint32), rows[key].view(np.uint32), err_msg=key)


def assert_mirrors_equal(a: Mirror, b: Mirror) -> None:
    assert a.seq == b.seq and a.version == b.version
    assert a.digest == b.digest
    assert_same_state(mirror_state(a), mirror_state(b), "mirror vs mirror")


# -- the client side ---------------------------------------------------------------------------------------------


def drain_to(replayer: Replayer, seq: int, timeout: float = 10.0) -> None:
    """Apply deltas until the replayer's mirror reaches ``seq`` (bounded)."""
    deadline = time.perf_counter() + timeout
    while replayer.mirror.seq < seq and time.perf_counter() < deadline:
        replayer.drain(block_until=min(deadline, time.perf_counter() + 0.05))
    assert replayer.mirror.seq == seq, f"mirror stuck at delta {replayer.mirror.seq}, server is at {seq}"


def collect_deltas(client: LaceroClient, count: int, timeout: float = 10.0, settle: float = 0.3) -> list:
    """Exactly the next ``count`` decoded deltas of ``client``; then waits ``settle`` s to make sure no more
    arrive (returns everything that came, so a caller can assert the count)."""
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < count:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        try:
            _, data = client.deltas.get(timeout=left)
        except queue.Empty:
            break
        out.append(client.decode_update(data))
    end = time.monotonic() + settle
    while (left := end - time.monotonic()) > 0:
        try:
            _, data = client.deltas.get(timeout=left)
        except queue.Empty:
            break
        out.append(client.decode_update(data))
    return out


def pose(client: str, seq: int, p, active: bool = True, q=UPRIGHT, t: float | None = None,
         tool: str = "scalpel") -> Pose:
    return Pose(client, seq, float(seq) if t is None else t, tool, tuple(float(c) for c in p),
                tuple(float(c) for c in q), active)


def stroke(client: str, xs, y: float = 0.0005, z: float = -0.004, first_seq: int = 1) -> list[Pose]:
    """Active upright poses along x at height z (one stroke)."""
    return [pose(client, first_seq + i, (x, y, z)) for i, x in enumerate(xs)]


class DropNth(queue.Queue):
    """A delta queue that loses the ``n``-th item put into it (1-based), as a lossy link would."""

    def __init__(self, n: int):
        super().__init__()
        self.n = n
        self.count = 0
        self.dropped = None

    def put(self, item, block=True, timeout=None):
        self.count += 1
        if self.count == self.n:
            self.dropped = item
            return
        super().put(item, block, timeout)


class CorruptFirstTear(queue.Queue):
    """A delta queue whose first delta that writes vertices arrives with its first vertex 1 mm off: a
    well-formed but wrong delta, as a corrupting link (or a buggy relay) would deliver it."""

    def __init__(self):
        super().__init__()
        self.corrupted = None

    def put(self, item, block=True, timeout=None):
        arrived, data = item
        if self.corrupted is None:
            delta = decode(data, max_bytes=1 << 30)
            if len(delta.vertex_pos):
                pos = delta.vertex_pos.copy()
                pos[0, 0] += np.float32(0.001)
                self.corrupted = delta.seq
                data = replace(delta, vertex_pos=pos).encode()
        super().put((arrived, data), block, timeout)


def triangles(mirror: Mirror) -> list:
    """The live faces as sorted position triples, each rotated to start at its smallest corner: the tissue's
    geometry independent of slot numbering."""
    out = []
    for tri in mirror.positions[mirror.live_faces()]:
        k = min(range(3), key=lambda i: tuple(tri[i]))
        out.append(tuple(map(tuple, np.roll(tri, -k, axis=0).tolist())))
    return sorted(out)
