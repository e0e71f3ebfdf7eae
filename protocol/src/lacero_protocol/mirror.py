"""A client's mirror of a session's tissue: what a headset keeps and draws, changed only by deltas.

It applies each delta with the same rule as the server (:func:`lacero_protocol.change.apply_topology`
semantics, on float32 positions as sent) and keeps the digest current from the delta alone, so after every
delta it can prove that it equals the server's state: ``mirror.digest == delta.digest``.
"""

from __future__ import annotations

import numpy as np

from . import digest as dg
from .messages import Delta, ProtocolError, Snapshot


class Mirror:
    def __init__(self, snapshot: Snapshot):
        self.session = snapshot.session
        n = len(snapshot.positions)
        cap_f = int(snapshot.face_ids.max()) + 1 if len(snapshot.face_ids) else 0
        self.positions = np.zeros((max(16, 2 * n), 3), np.float32)
        self.positions[:n] = snapshot.positions
        self.vertex_count = n
        self.face_vert = np.zeros((max(16, 2 * cap_f), 3), np.uint32)
        self.face_alive = np.zeros(len(self.face_vert), bool)
        self.face_vert[snapshot.face_ids] = snapshot.face_vert
        self.face_alive[snapshot.face_ids] = True
        self.seq = snapshot.seq
        self.version = snapshot.version
        self.transform = snapshot.transform
        self.digest = dg.full_digest(self.positions[:n], snapshot.face_ids, snapshot.face_vert)
        if self.digest != snapshot.digest:
            raise ProtocolError("snapshot digest does not match its content", "digest_mismatch")

    def _grow(self, nv: int, nf: int) -> None:
        if nv > len(self.positions):
            g = np.zeros((max(nv, 2 * len(self.positions)), 3), np.float32)
            g[: len(self.positions)] = self.positions
            self.positions = g
        if nf > len(self.face_vert):
            cap = max(nf, 2 * len(self.face_vert))
            fv = np.zeros((cap, 3), np.uint32)
            fv[: len(self.face_vert)] = self.face_vert
            fa = np.zeros(cap, bool)
            fa[: len(self.face_alive)] = self.face_alive
            self.face_vert, self.face_alive = fv, fa

    def apply(self, delta: Delta) -> bool:
        """Apply a delta that follows this mirror's ``seq``; return whether the digest then matches."""
        if delta.prev != self.seq:
            raise ProtocolError(f"delta {delta.seq} follows {delta.prev}, the mirror is at {self.seq}", "gap")
        nv = max(self.vertex_count, int(delta.vertex_ids.max()) + 1 if len(delta.vertex_ids) else 0)
        nf = int(delta.face_ids.max()) + 1 if len(delta.face_ids) else 0
        if len(delta.vertex_ids):
            fresh = np.setdiff1d(np.arange(self.vertex_count, nv), delta.vertex_ids)
            if len(fresh):
                raise ProtocolError("delta leaves a gap in the vertex slots", "bad_delta")
        self._grow(nv, nf)
        d = self.digest
        # 1. removed faces
        rem = delta.face_removed
        if len(rem):
            if rem.max() >= len(self.face_alive) or not self.face_alive[rem].all():
                raise ProtocolError("delta removes a face that is not alive", "bad_delta")
            d = dg.sub(d, dg.total(dg.face_terms(rem, self.face_vert[rem])))
            self.face_alive[rem] = False
        # 2. vertices: new slots, and moved ones
        for ids, pos in ((delta.vertex_ids, delta.vertex_pos), (delta.moved_ids, delta.moved_pos)):
            if not len(ids):
                continue
            old = ids[ids < self.vertex_count]
            if len(old):
                d = dg.sub(d, dg.total(dg.vertex_terms(old, self.positions[old])))
            self.positions[ids] = pos
            self.vertex_count = max(self.vertex_count, int(ids.max()) + 1)
            d = dg.add(d, dg.total(dg.vertex_terms(ids, self.positions[ids])))
        # 3. written faces (a face written over a live one replaces it)
        fid = delta.face_ids
        if len(fid):
            if len(delta.face_vert) and delta.face_vert.max() >= self.vertex_count:
                raise ProtocolError("delta face refers to a vertex slot that does not exist", "bad_delta")
            live = fid[self.face_alive[fid]]
            if len(live):
                d = dg.sub(d, dg.total(dg.face_terms(live, self.face_vert[live])))
            self.face_vert[fid] = delta.face_vert
            self.face_alive[fid] = True
            d = dg.add(d, dg.total(dg.face_terms(fid, delta.face_vert)))
        self.digest = d
        self.seq = delta.seq
        self.version = delta.version
        return d == delta.digest

    def live_faces(self) -> np.ndarray:
        return self.face_vert[self.face_alive]

    def full_digest(self) -> int:
        ids = np.flatnonzero(self.face_alive)
        return dg.full_digest(self.positions[: self.vertex_count], ids, self.face_vert[ids])

    def write_obj(self, path) -> None:
        """The mirror as a Wavefront OBJ (positions and live faces), for any mesh viewer."""
        used = np.unique(self.live_faces())
        remap = np.full(self.vertex_count, -1, np.int64)
        remap[used] = np.arange(len(used))
        with open(path, "w") as fh:
            fh.write(f"# Lacero mirror of session {self.session}, delta {self.seq}\n")
            for x, y, z in self.positions[used]:
                fh.write(f"v {x:.7g} {y:.7g} {z:.7g}\n")
            for a, b, c in remap[self.live_faces()] + 1:
                fh.write(f"f {a} {b} {c}\n")
