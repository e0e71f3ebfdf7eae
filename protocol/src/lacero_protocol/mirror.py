"""A client's mirror of a session's tissue: what a headset keeps and draws, changed only by deltas.

It applies each delta with the same rule as the server (:func:`lacero_protocol.change.apply_topology`
semantics, on float32 positions as sent) and keeps the digest current from the delta alone, so after every
delta it can prove that it equals the server's state: ``mirror.digest == delta.digest``.
"""

from __future__ import annotations

import numpy as np

from . import digest as dg
from .messages import Delta, Frame, ProtocolError, Snapshot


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
        # per-corner attributes, when the tissue has them (not covered by the digest)
        self.face_uv = self._attr(snapshot.face_uv, 6, snapshot.face_ids)
        self.face_normal = self._attr(snapshot.face_normal, 9, snapshot.face_ids)
        self.seq = snapshot.seq
        self.version = snapshot.version
        self.transform = snapshot.transform
        self.digest = dg.full_digest(self.positions[:n], snapshot.face_ids, snapshot.face_vert)
        if self.digest != snapshot.digest:
            raise ProtocolError("snapshot digest does not match its content", "digest_mismatch")

    def _attr(self, rows, cols, ids):
        if not len(rows):
            return None
        arr = np.zeros((len(self.face_vert), cols), np.float32)
        arr[ids] = rows
        return arr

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
            for name in ("face_uv", "face_normal"):
                old = getattr(self, name)
                if old is not None:
                    g = np.zeros((cap, old.shape[1]), np.float32)
                    g[: len(old)] = old
                    setattr(self, name, g)

    def apply(self, delta: Delta | Frame) -> bool:
        """Apply a delta or a frame that follows this mirror's ``seq``; return whether the digest then matches.

        Raises ProtocolError (and changes nothing) for an update that does not follow, or that does not fit
        this mirror (a removed face that is not alive, a face on a vertex slot that does not exist, a gap in
        the vertex slots)."""
        if isinstance(delta, Frame):
            return self._apply_frame(delta)
        if delta.prev != self.seq:
            raise ProtocolError(f"delta {delta.seq} follows {delta.prev}, the mirror is at {self.seq}", "gap")
        count = self.vertex_count
        vid, mid, rem, fid = delta.vertex_ids, delta.moved_ids, delta.face_removed, delta.face_ids
        vrows = np.concatenate([vid, mid]) if len(mid) else vid
        vpos = np.concatenate([delta.vertex_pos, delta.moved_pos]) if len(mid) else delta.vertex_pos
        nv = max(count, int(vrows.max()) + 1) if len(vrows) else count
        if nv > count:
            new = vrows[vrows >= count]
            # the server writes new slots in increasing order: then their number alone shows there is no gap
            if len(new) != nv - count or (len(new) > 1 and not (new[1:] > new[:-1]).all()):
                seen = np.zeros(nv - count, bool)
                seen[new - count] = True
                if not seen.all():
                    raise ProtocolError("delta leaves a gap in the vertex slots", "bad_delta")
        if len(rem) and (rem.max() >= len(self.face_alive) or not self.face_alive[rem].all()):
            raise ProtocolError("delta removes a face that is not alive", "bad_delta")
        if len(delta.face_vert) and delta.face_vert.max() >= nv:
            raise ProtocolError("delta face refers to a vertex slot that does not exist", "bad_delta")
        # Checked: from here on the delta applies. Terms leaving the state: removed faces, old positions of
        # rewritten vertex slots, faces written over live ones (after the removals). Terms entering: the written
        # vertices and faces.
        self._grow(nv, int(fid.max()) + 1 if len(fid) else 0)
        self.face_alive[rem] = False
        old_v = vrows[vrows < count]
        over = fid[self.face_alive[fid]]
        v_slots = np.concatenate([old_v, vrows])
        v_pos = np.concatenate([self.positions[old_v], vpos])
        f_slots = np.concatenate([rem, over, fid])
        f_vert = np.concatenate([self.face_vert[rem], self.face_vert[over], delta.face_vert])
        negative = np.zeros(len(v_slots) + len(f_slots), bool)
        negative[: len(old_v)] = True
        negative[len(v_slots): len(v_slots) + len(rem) + len(over)] = True
        change = dg.signed_total(v_slots, v_pos, f_slots, f_vert, negative)
        self.positions[vrows] = vpos
        self.vertex_count = nv
        self.face_vert[fid] = delta.face_vert
        self.face_alive[fid] = True
        if self.face_uv is not None and len(delta.face_uv):
            self.face_uv[fid] = delta.face_uv
        if self.face_normal is not None and len(delta.face_normal):
            self.face_normal[fid] = delta.face_normal
        self.digest = dg.add(self.digest, change)
        self.seq = delta.seq
        self.version = delta.version
        return self.digest == delta.digest

    def _apply_frame(self, frame: Frame) -> bool:
        if frame.prev != self.seq:
            raise ProtocolError(f"frame {frame.seq} follows {frame.prev}, the mirror is at {self.seq}", "gap")
        if frame.version != self.version:
            raise ProtocolError(f"frame {frame.seq} is at topology version {frame.version}, the mirror at "
                                f"{self.version}", "bad_delta")
        slots = frame.slots()
        ids = np.concatenate([slots, frame.exact_ids]) if len(frame.exact_ids) else slots
        if len(ids) and ids.max() >= self.vertex_count:
            raise ProtocolError("frame moves a vertex slot that does not exist", "bad_delta")
        if len(np.unique(ids)) != len(ids):
            raise ProtocolError("frame moves a vertex slot twice", "bad_delta")
        pos = frame.positions()
        if len(frame.exact_ids):
            pos = np.concatenate([pos, frame.exact_pos])
        old = self.positions[ids]
        negative = np.zeros(2 * len(ids), bool)
        negative[: len(ids)] = True
        change = dg.signed_total(np.concatenate([ids, ids]), np.concatenate([old, pos]), np.zeros(0, np.int64),
                                 np.zeros((0, 3), np.uint32), negative)
        self.positions[ids] = pos
        self.digest = dg.add(self.digest, change)
        self.seq = frame.seq
        self.version = frame.version
        return self.digest == frame.digest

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
