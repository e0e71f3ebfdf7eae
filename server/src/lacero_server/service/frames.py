"""Frames: the vertex positions the soft body moved, as the clients will draw them.

A vertex goes into a frame when it has moved more than the threshold (0.1 mm, or a thousandth of a small
tissue's size) from the value last sent for it. Positions travel quantised to 16 bits per axis within the
session's box: the tissue's rest bounding box grown by its largest extent on every side, so a grabbed and
stretched tissue stays inside it; a vertex dragged beyond the box travels as float32. When the body comes to
rest a final frame sends, as float32, every vertex whose drawn value still differs from where it is, so
mirrors end exactly on the server's state.

``sent32`` is the client-visible position of every vertex slot, the state the digest covers.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from lacero_protocol import digest as dg
from lacero_protocol.messages import dequantise

from .digest import vertex_total

THRESHOLD = 1e-4  # metres
_NO_IDS = np.zeros(0, np.uint32)
QMAX = 65535


@njit(cache=True, nogil=True)
def moved_vertices(nvert, pos, sent32, ref, thr2, final, out):
    """Drawn vertex slots that moved more than sqrt(thr2) from their sent value (with ``final``: whose
    float32 value differs at all). Returns the count written to ``out``."""
    n = 0
    for v in range(nvert):
        if ref[v] <= 0:
            continue
        if final:
            if (np.float32(pos[v, 0]) != sent32[v, 0] or np.float32(pos[v, 1]) != sent32[v, 1]
                    or np.float32(pos[v, 2]) != sent32[v, 2]):
                out[n] = v
                n += 1
            continue
        dx = pos[v, 0] - sent32[v, 0]
        dy = pos[v, 1] - sent32[v, 1]
        dz = pos[v, 2] - sent32[v, 2]
        if dx * dx + dy * dy + dz * dz > thr2:
            out[n] = v
            n += 1
    return n


class FrameEncoder:
    """The session's quantisation box and the positions its clients have (``sent32``)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, positions: np.ndarray):
        size = float((hi - lo).max())
        origin = (lo - size).astype(np.float32)
        span = (hi - lo) + 2.0 * size
        self.origin = tuple(float(c) for c in origin)
        # float32 steps, so origin + q * step is exact in float64 up to its single rounding
        self.step = tuple(float(np.float32(c / QMAX)) for c in span)
        self._origin = np.array(self.origin)
        self._step = np.array(self.step)
        self.threshold = min(THRESHOLD, 1e-3 * size)
        self.sent32 = np.zeros((max(16, 2 * len(positions)), 3), np.float32)
        self.sent32[: len(positions)] = positions
        self._ids = np.empty(len(self.sent32), np.int64)

    def wrote(self, ids: np.ndarray, pos32: np.ndarray) -> None:
        """Vertex slots sent by a delta (new vertices of a tear)."""
        if len(ids) and int(ids.max()) >= len(self.sent32):
            grown = np.zeros((max(int(ids.max()) + 1, 2 * len(self.sent32)), 3), np.float32)
            grown[: len(self.sent32)] = self.sent32
            self.sent32 = grown
            self._ids = np.empty(len(grown), np.int64)
        self.sent32[ids] = pos32

    def encode(self, nvert: int, pos: np.ndarray, ref: np.ndarray, final: bool = False):
        """The next frame's content, or None when nothing moved enough: (ids, mask, q, exact_ids, exact_pos,
        digest change), with the quantised slots as ``ids`` or as ``mask`` bits, whichever is smaller.
        ``sent32`` is updated to what the frame makes the clients draw."""
        k = moved_vertices(nvert, pos, self.sent32, ref, self.threshold ** 2, final, self._ids)
        if k == 0:
            return None
        ids = self._ids[:k].copy()
        p = pos[ids]
        if final:
            inside = np.zeros(k, bool)
        else:
            qf = np.rint((p - self._origin) / self._step)
            inside = ((qf >= 0) & (qf <= QMAX)).all(axis=1)
        q = qf[inside].astype(np.uint16) if inside.any() else np.zeros((0, 3), np.uint16)
        qi, xi = ids[inside], ids[~inside]
        new_q = dequantise(q, self.origin, self.step)
        new_x = p[~inside].astype(np.float32)
        order = np.concatenate([qi, xi])
        new32 = np.concatenate([new_q, new_x])
        change = dg.sub(vertex_total(order, new32), vertex_total(order, self.sent32[order]))
        self.sent32[order] = new32
        if 4 * len(qi) > (nvert + 7) // 8:  # a bit per slot is smaller than 4 bytes per moved one
            bits = np.zeros(nvert, np.uint8)
            bits[qi] = 1
            return _NO_IDS, np.packbits(bits, bitorder="little").tobytes(), q, xi.astype(np.uint32), new_x, change
        return qi.astype(np.uint32), b"", q, xi.astype(np.uint32), new_x, change
