"""The state digest of protocol/PROTOCOL.md as numba kernels, for the server's per-delta update.

Bit for bit the same function as ``lacero_protocol.digest`` (the numpy reference a client runs); a parity
test holds them together.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from lacero_protocol.digest import FACE_KEY, VERTEX_KEY

_VK = np.uint64(VERTEX_KEY)
_FK = np.uint64(FACE_KEY)


@njit(cache=True, nogil=True)
def _mix(z):
    z = z ^ (z >> np.uint64(30))
    z = z * np.uint64(0xBF58476D1CE4E5B9)
    z = z ^ (z >> np.uint64(27))
    z = z * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True, nogil=True)
def _term(key, w0, w1, w2, w3):
    h = _mix(key ^ w0)
    h = _mix(h ^ w1)
    h = _mix(h ^ w2)
    return _mix(h ^ w3)


@njit(cache=True, nogil=True)
def term_sum(key, slots, words):
    """Sum of chain(key, slot, w0, w1, w2) over rows; slots int64 (n,), words int64 (n, 3)."""
    acc = np.uint64(0)
    for i in range(slots.shape[0]):
        acc += _term(key, np.uint64(slots[i]), np.uint64(words[i, 0]), np.uint64(words[i, 1]),
                     np.uint64(words[i, 2]))
    return acc


# One dtype per argument, so one compiled signature serves every caller (and warm-up compiles it).


def vertex_total(slots: np.ndarray, pos32: np.ndarray) -> int:
    """Vertex terms: the words are the float32 bit patterns of the positions."""
    bits = np.ascontiguousarray(pos32, np.float32).view(np.uint32).astype(np.int64)
    return int(term_sum(_VK, np.ascontiguousarray(slots, np.int64), bits))


def face_total(slots: np.ndarray, face_vert: np.ndarray) -> int:
    return int(term_sum(_FK, np.ascontiguousarray(slots, np.int64), np.ascontiguousarray(face_vert, np.int64)))


@njit(cache=True, nogil=True)
def change_kernel(vslots, bits, fslots, fv, gone_slots, gone_fv):
    """Terms entering (vertices with float32 bit patterns ``bits``, faces) minus faces leaving, mod 2**64."""
    acc = np.uint64(0)
    for i in range(vslots.shape[0]):
        acc += _term(_VK, np.uint64(vslots[i]), np.uint64(bits[i, 0]), np.uint64(bits[i, 1]), np.uint64(bits[i, 2]))
    for i in range(fslots.shape[0]):
        acc += _term(_FK, np.uint64(fslots[i]), np.uint64(fv[i, 0]), np.uint64(fv[i, 1]), np.uint64(fv[i, 2]))
    for i in range(gone_slots.shape[0]):
        acc -= _term(_FK, np.uint64(gone_slots[i]), np.uint64(gone_fv[i, 0]), np.uint64(gone_fv[i, 1]),
                     np.uint64(gone_fv[i, 2]))
    return acc


def change_total(vertex_slots, pos32, face_slots, face_vert, removed_slots, removed_vert) -> int:
    """What a change record adds to the digest: its vertices and faces in, the removed faces (with the corners
    they had) out; one compiled pass. Slots and corners int32, positions float32."""
    return int(change_kernel(np.ascontiguousarray(vertex_slots, np.int32),
                             np.ascontiguousarray(pos32, np.float32).view(np.uint32),
                             np.ascontiguousarray(face_slots, np.int32), np.ascontiguousarray(face_vert, np.int32),
                             np.ascontiguousarray(removed_slots, np.int32),
                             np.ascontiguousarray(removed_vert, np.int32)))
