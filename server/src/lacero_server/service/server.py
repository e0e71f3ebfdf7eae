"""``lacero-server serve``: many tissue sessions behind one Zenoh session.

Key expressions and messages are in protocol/PROTOCOL.md. The server declares one queryable for every
session's ``join``, ``snapshot`` and ``control`` queries and one subscriber for every session's poses.
Their callbacks only decode and enqueue: session creation (which may read a mesh file) runs on an admin
worker, everything else on the session's own worker, so a slow or busy session never stalls the others.
Bad input gets an error reply (queries) or a log line (publications); it changes no state.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from lacero_protocol import keys
from lacero_protocol.messages import (Ack, Control, Error, Join, Joined, Pose, ProtocolError, SnapshotRequest,
                                      decode)

from ..mesh.default_tissue import slab
from ..mesh.tissue import TissueMesh
from ..softbody.body import PhysicsParams
from ..softbody.particles import check_range
from .session import CapError, Session, SessionLimits

log = logging.getLogger("lacero.server")


@dataclass
class ServerConfig:
    mesh_roots: list[Path] = field(default_factory=lambda: [Path.cwd()])
    max_sessions: int = 64
    max_vertices: int = 500_000
    idle_timeout: float = 600.0
    max_message_bytes: int = 1 << 20
    physics_rate: float = 90.0


#: what each query channel of a session takes
_QUERY_KINDS = {"join": Join, "snapshot": SnapshotRequest, "control": Control}
#: control ops any client may send (they change nothing, or only the sender's own standing); the others, which
#: change the session, are its joined clients' alone
_ANYONE_OPS = frozenset({"leave", "get_physics", "particles", "get_animation"})


class _Refused(Exception):
    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def default_tissue() -> TissueMesh:
    pos, faces = slab()
    return TissueMesh(pos, faces)


class Server:
    def __init__(self, zsession: zenoh.Session, config: ServerConfig):
        self.z = zsession
        self.config = config
        self.roots = [Path(os.path.realpath(r)) for r in config.mesh_roots]
        self.sessions: dict[str, Session] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        # per session: the mesh file it was made from and the name its creator gave it (None, None: the default)
        self._sources: dict[str, tuple[Path | None, str | None]] = {}
        self._lock = threading.Lock()
        self._admin: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._admin_loop, name="admin", daemon=True),
                         threading.Thread(target=self._expiry_loop, name="expiry", daemon=True)]
        for t in self._threads:
            t.start()
        self._queryable = self.z.declare_queryable(keys.ALL_QUERIES, self._on_query)
        self._subscriber = self.z.declare_subscriber(keys.ALL_POSES, self._on_pose)

    # -- zenoh callbacks: decode and enqueue only ---------------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            sid, channel, _ = keys.parse(key)
            keys.check_id(sid, "session id")
            if channel not in _QUERY_KINDS or key.count("/") != 4:
                raise ValueError(f"{key!r} is no query channel of a session (join, snapshot or control)")
            payload = query.payload.to_bytes() if query.payload is not None else b""
            msg = decode(payload, self.config.max_message_bytes)
        except (ValueError, ProtocolError) as exc:
            code = getattr(exc, "code", "bad_request")
            self._reply(query, Error(code, str(exc), key))
            return
        if not isinstance(msg, _QUERY_KINDS[channel]):
            self._reply(query, Error("unexpected_kind", f"a {msg.KIND!r} message does not belong on {channel!r}",
                                     key))
            return
        session = self.sessions.get(sid)
        if session is not None:
            session.heard_from(msg.client)
        if channel == "join":
            self._admin.put((self._join, query, sid, msg))
            return
        if session is None:
            self._reply(query, Error("unknown_session", f"no session {sid!r} on this server", key))
            return
        if channel == "snapshot":
            session.submit(lambda: self._reply(query, session.snapshot()))
        else:
            # on the session's worker, in the order the queries came: a leave sent just before is done first
            session.submit(lambda: self._control(query, session, msg))

    def _on_pose(self, sample: zenoh.Sample) -> None:
        received = time.perf_counter()
        key = str(sample.key_expr)
        try:
            sid, _, client = keys.parse(key)
            msg = decode(sample.payload.to_bytes(), self.config.max_message_bytes, expect=Pose)
            if msg.client != client:
                raise ProtocolError(f"pose from client {msg.client!r} published on {client!r}'s key", "bad_pose")
        except (ValueError, ProtocolError) as exc:
            log.warning("dropped publication on %s: %s", key, exc)
            return
        session = self.sessions.get(sid)
        if session is None:
            log.warning("dropped pose on %s: no session %r", key, sid)
            return
        session.heard_from(msg.client)

        def work():
            err = session.handle_pose(msg, received)
            if err is not None:
                log.warning("session %s: %s", sid, err.message)
        session.submit(work)

    # -- replies ---------------------------------------------------------------------------------------------------

    def _reply(self, query: zenoh.Query, msg) -> None:
        try:
            query.reply(query.key_expr, msg.encode())
        except Exception as exc:  # the querier may have gone; nothing to undo
            log.debug("reply failed: %s", exc)
        finally:
            query.drop()

    # -- admin work ----------------------------------------------------------------------------------------------

    def _admin_loop(self) -> None:
        while True:
            item = self._admin.get()
            if item is None:
                return
            fn, *args = item
            try:
                fn(*args)
            except Exception:
                log.exception("admin work failed")
                self._reply(args[0], Error("internal", "the server failed to handle this request", ""))

    def resolve_mesh(self, name: str) -> Path:
        """A mesh path the server may read: inside a mesh root after resolving symbolic links."""
        if not name:
            raise ValueError("the mesh name is empty (nil names the built-in default tissue)")
        if "\0" in name:
            raise ValueError(f"mesh {name[:80]!r}: a file name cannot hold a NUL character")
        try:
            path = Path(os.path.realpath(name))
            if not any(path == r or r in path.parents for r in self.roots):
                raise ValueError(f"mesh {name!r} is outside the folders this server may read")
            if not path.is_file():
                raise ValueError(f"mesh {name!r} does not exist")
        except OSError as exc:  # a name too long for the file system, say
            raise ValueError(f"mesh {name[:80]!r}: {exc.strerror}") from None
        return path

    def _join(self, query, sid: str, msg: Join) -> None:
        key = str(query.key_expr)
        try:
            source = None if msg.mesh is None else self.resolve_mesh(msg.mesh)
        except ValueError as exc:
            self._reply(query, Error("bad_mesh", str(exc), key))
            return
        with self._lock:
            session = self.sessions.get(sid)
        held_path, held_name = self._sources.get(sid, (None, None))
        if session is not None and held_path != source:
            # the session's tissue is its creator's: a joiner naming another mesh would draw one it did not ask for
            held = "the default tissue" if held_name is None else f"another mesh ({Path(held_name).name!r}, as its " \
                "creator named it)"
            wanted = "the default tissue" if msg.mesh is None else repr(msg.mesh)
            self._reply(query, Error("bad_mesh", f"session {sid!r} holds {held}, not {wanted}", key))
            return
        if session is None:
            if len(self.sessions) >= self.config.max_sessions:
                self._reply(query, Error("session_cap", f"this server holds its cap of {self.config.max_sessions} "
                                         "sessions", key))
                return
            try:
                physics = PhysicsParams(d=msg.d, rate=self.config.physics_rate).checked()
            except ValueError as exc:
                self._reply(query, Error("bad_physics", str(exc), key))
                return
            try:
                make, skin = self._mesh_factory(source)
                mesh = make()
            except ValueError as exc:  # named as the client named it: the server's own folders are its business
                self._reply(query, Error("bad_mesh", self._public(str(exc), source, msg.mesh), key))
                return
            if physics.d is not None:
                try:
                    check_range(mesh.vertex_pos[: mesh.vertex_count], physics.d)
                except ValueError as exc:
                    self._reply(query, Error("bad_physics", str(exc), key))
                    return
            if mesh.vertex_count > self.config.max_vertices:
                self._reply(query, Error("vertex_cap", f"mesh has {mesh.vertex_count} vertices, over the cap of "
                                         f"{self.config.max_vertices}", key))
                return
            pub = self.z.declare_publisher(keys.delta(sid), congestion_control=zenoh.CongestionControl.BLOCK,
                                           express=True)
            session = Session(sid, lambda first=[mesh]: first.pop() if first else make(), msg.width,
                              msg.blade_length, pub.put, SessionLimits(self.config.max_vertices), physics, skin)
            with self._lock:
                self.sessions[sid] = session
                self._publishers[sid] = pub
                self._sources[sid] = (source, msg.mesh)
            log.info("session %s created for %s (%s, %d vertices, width %g)", sid, msg.client,
                     msg.mesh or "default tissue", mesh.vertex_count, msg.width)

        def joined():
            session.admit(msg.client, msg.blade_length)  # one joining again may number its poses afresh
            self._reply(query, Joined(sid, msg.client, session.seq, session.mesh.version, session.width,
                                      session.mesh.vertex_count, session.face_count,
                                      tuple(session.transform.ravel())))
        session.submit(joined)

    def _public(self, text: str, source: Path | None, name: str | None) -> str:
        """An error's text as a client may see it: the mesh as the client named it, and the server's mesh folders
        (which a reader's message may name, e.g. trimesh's for a glTF buffer outside them) as 'the mesh folder'."""
        mark = "\0mesh\0"
        if source is not None and name:
            text = text.replace(str(source), mark)
        for root in sorted(self.roots, key=lambda r: -len(str(r))):
            text = text.replace(str(root), "the mesh folder")
        return text.replace(mark, name or "")

    def _mesh_factory(self, path: Path | None):
        """(a function making the session's tissue mesh afresh, (skinned model, placement) or None), from a path
        that ``resolve_mesh`` gave, or None for the default tissue."""
        if path is None:
            return default_tissue, None
        from ..mesh.io import MeshError, load_mesh
        from ..skin.glbio import load_skinned, skinned_document
        document = skinned_document(path)
        if document is not None:
            try:
                loaded = load_skinned(path, document)
            except MeshError as exc:
                raise ValueError(str(exc)) from None
            return loaded.session_parts()
        try:
            loaded = load_mesh(path)
        except MeshError as exc:
            raise ValueError(str(exc)) from None
        # the corner attributes a client draws with; a scene's node bookkeeping stays with the file
        return loaded.mesh.maker(("uv", "normal")), None

    def _control(self, query, session: Session, msg: Control) -> None:
        key = str(query.key_expr)
        reply = None
        if msg.op not in _ANYONE_OPS and msg.client not in session.clients:
            self._reply(query, Error("not_joined", f"client {msg.client!r} has not joined session {session.id!r}: "
                                     f"only its clients may {msg.op}", key))
            return
        if msg.op == "close":  # the admin worker removes sessions
            self._admin.put((self._close, query, session.id, msg))
            return
        try:
            if msg.op == "leave":
                session.dismiss(msg.client)
            elif msg.op == "reset":
                session.reset(msg.client)
            elif msg.op == "set_transform":
                try:
                    session.set_transform(msg.transform)
                except ValueError as exc:
                    raise _Refused("bad_transform", str(exc)) from None
            elif msg.op == "set_physics":
                try:
                    reply = session.set_physics(msg.client, **{k: getattr(msg, k) for k in Control.PHYSICS})
                except ValueError as exc:
                    raise _Refused("bad_physics", str(exc)) from None
            elif msg.op == "get_physics":
                reply = session.physics_reply()
            elif msg.op == "place_collider":
                try:
                    session.place_collider(msg.name, msg.centre, msg.radius)
                except CapError as exc:
                    raise _Refused("collider_cap", str(exc)) from None
                except ValueError as exc:
                    raise _Refused("bad_physics", str(exc)) from None
            elif msg.op == "remove_collider":
                try:
                    session.remove_collider(msg.name)
                except KeyError as exc:
                    raise _Refused("unknown_collider", exc.args[0]) from None
            elif msg.op == "particles":
                reply = session.particles_reply()
            elif msg.op in ("play", "pause", "seek", "get_animation"):
                try:
                    reply = session.animation_reply() if msg.op == "get_animation" and session.skinned else \
                        session.animate(msg.op, msg.clip, msg.time, msg.loop)
                except ValueError as exc:
                    raise _Refused("not_animated", str(exc)) from None
                except KeyError as exc:
                    raise _Refused("unknown_clip", exc.args[0]) from None
        except _Refused as exc:
            self._reply(query, Error(exc.code, exc.message, key))
            return
        self._reply(query, reply or Ack(session.id, msg.op, session.seq, session.mesh.version))

    def _close(self, query, sid: str, msg: Control) -> None:
        session = self._remove(sid)
        if session is not None:
            self._reply(query, Ack(sid, "close", session.seq, session.mesh.version))
        else:
            self._reply(query, Error("unknown_session", f"no session {sid!r}", str(query.key_expr)))

    def _remove(self, sid: str):
        with self._lock:
            session = self.sessions.pop(sid, None)
            pub = self._publishers.pop(sid, None)
            self._sources.pop(sid, None)
        if session is not None:
            session.stop()
            log.info("session %s closed", sid)
        if pub is not None:
            try:
                pub.undeclare()
            except Exception as exc:  # zenoh may have dropped it already; the session is gone either way, and
                log.warning("session %s: undeclaring its publisher failed: %s", sid, exc)  # close() goes on
        return session

    def _expiry_loop(self) -> None:
        """Expire idle sessions; an idle timeout of 0 means sessions never expire."""
        timeout = self.config.idle_timeout
        while not self._stop.wait(min(1.0, timeout / 4) if timeout > 0 else 1.0):
            if timeout <= 0:
                continue
            now = time.monotonic()
            for sid, s in list(self.sessions.items()):
                if now - s.last_activity > self.config.idle_timeout:
                    log.info("session %s expired after %.0f s idle", sid, self.config.idle_timeout)
                    self._remove(sid)

    def close(self) -> None:
        """Stop taking messages, then stop every worker and wait for it, before the zenoh session closes."""
        self._queryable.undeclare()
        self._subscriber.undeclare()
        self._stop.set()
        self._admin.put(None)
        removed = [self._remove(sid) for sid in list(self.sessions)]
        for t in self._threads:
            t.join(5.0)
        for session in removed:
            if session is not None:
                session.join_worker(5.0)
