"""The state digest: a 64-bit hash of exactly what a client renders, updated per delta in O(delta).

    mix(z)       = splitmix64 finaliser: z ^= z >> 30; z *= 0xBF58476D1CE4E5B9; z ^= z >> 27;
                   z *= 0x94D049BB133111EB; z ^= z >> 31            (all arithmetic modulo 2**64)
    chain(k, w…) = h = mix(k ^ w0); h = mix(h ^ w1); …               (each word w as an unsigned 64-bit int)
    vertex term  = chain(0x9E3779B97F4A7C15, slot, bits(x), bits(y), bits(z))
                   bits(·) = the IEEE-754 binary32 bit pattern of the coordinate as sent, as uint32
    face term    = chain(0xD1B54A32D192ED03, slot, v0, v1, v2)
    digest       = (sum of the vertex terms of slots 0 .. vertex_count-1
                    + sum of the face terms of live faces) modulo 2**64

A sum of per-element terms changes by the terms of what a delta adds, removes or moves, so both sides update
it from the change alone; a full recomputation is only needed to check.
"""

from __future__ import annotations

import numpy as np

VERTEX_KEY = np.uint64(0x9E3779B97F4A7C15)
FACE_KEY = np.uint64(0xD1B54A32D192ED03)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    z = z ^ (z >> np.uint64(30))
    z = z * _M1
    z = z ^ (z >> np.uint64(27))
    z = z * _M2
    return z ^ (z >> np.uint64(31))


def _chain(key: np.uint64, words: np.ndarray) -> np.ndarray:
    """words: uint64 (n, k). Returns uint64 (n,)."""
    h = _mix(key ^ words[:, 0])
    for j in range(1, words.shape[1]):
        h = _mix(h ^ words[:, j])
    return h


def vertex_terms(slots: np.ndarray, pos32: np.ndarray) -> np.ndarray:
    """Terms of vertices at ``slots`` (n,) with float32 positions ``pos32`` (n, 3)."""
    pos32 = np.ascontiguousarray(pos32, dtype="<f4")
    words = np.empty((len(slots), 4), np.uint64)
    words[:, 0] = np.asarray(slots, np.uint64)
    words[:, 1:] = pos32.view("<u4").astype(np.uint64)
    with np.errstate(over="ignore"):
        return _chain(VERTEX_KEY, words)


def face_terms(slots: np.ndarray, face_vert: np.ndarray) -> np.ndarray:
    """Terms of faces at ``slots`` (m,) with corners ``face_vert`` (m, 3)."""
    words = np.empty((len(slots), 4), np.uint64)
    words[:, 0] = np.asarray(slots, np.uint64)
    words[:, 1:] = np.asarray(face_vert, np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):
        return _chain(FACE_KEY, words)


def total(terms: np.ndarray) -> int:
    """Sum of terms modulo 2**64, as a Python int."""
    with np.errstate(over="ignore"):
        return int(np.sum(terms, dtype=np.uint64))


def add(a: int, b: int) -> int:
    return (a + b) & 0xFFFFFFFFFFFFFFFF


def sub(a: int, b: int) -> int:
    return (a - b) & 0xFFFFFFFFFFFFFFFF


_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)


def signed_total(vertex_slots, pos32, face_slots, face_vert, negative) -> int:
    """Sum modulo 2**64 of vertex terms and face terms in one pass, each row subtracted where ``negative``
    (one bool per vertex row, then per face row) is set. This is the per-delta update: the four words of every
    row are chained in place, a few dozen array operations whatever the delta's size (numpy integer arrays
    wrap modulo 2**64 silently)."""
    nv, nf = len(vertex_slots), len(face_slots)
    words = np.empty((4, nv + nf), np.uint64)
    words[0, :nv] = vertex_slots
    words[0, :nv] ^= VERTEX_KEY
    words[1:, :nv] = np.ascontiguousarray(pos32, dtype="<f4").view("<u4").T
    words[0, nv:] = face_slots
    words[0, nv:] ^= FACE_KEY
    words[1:, nv:] = np.asarray(face_vert).T
    h = words[0]
    t = np.empty_like(h)
    for j in range(4):
        if j:
            h ^= words[j]
        np.right_shift(h, _S30, out=t)
        h ^= t
        h *= _M1
        np.right_shift(h, _S27, out=t)
        h ^= t
        h *= _M2
        np.right_shift(h, _S31, out=t)
        h ^= t
    everything = int(h.sum(dtype=np.uint64))
    minus = int(h[negative].sum(dtype=np.uint64))
    return (everything - 2 * minus) & 0xFFFFFFFFFFFFFFFF


def full_digest(pos32: np.ndarray, face_slots: np.ndarray, face_vert: np.ndarray) -> int:
    """The digest from scratch: vertex slots 0 .. len(pos32)-1 and the given live faces."""
    return add(total(vertex_terms(np.arange(len(pos32)), pos32)), total(face_terms(face_slots, face_vert)))
