"""The change record: the one definition of how a tear changes a mesh.

The server's tissue state and a client's mirror both change only by applying change records, with the same
function, so they cannot drift apart. A record lists, in this order of application:

1. ``face_removed``: face slots that die (faces split, rewired or cut away);
2. ``vertex_ids`` / ``vertex_pos``: vertices written into new slots;
3. ``face_ids`` / ``face_vert``: faces written into slots (a slot freed in step 1 may be written again).

``face_root`` and ``face_bary`` say where each written face came from: the slot, before the change, of the
face it was cut from, and its corners' barycentric coordinates with respect to that face's corners. A holder
of per-corner attributes (normals, UVs, skin weights) interpolates them with these coordinates, so new
vertices carry attributes consistent with their positions.

Arrays: ``vertex_ids`` int32 (n,), ``vertex_pos`` float64 (n, 3) in mesh units (metres), ``face_removed``
int32 (r,), ``face_ids`` int32 (m,), ``face_vert`` int32 (m, 3) counter-clockwise corners, ``face_root``
int32 (m,), ``face_bary`` float64 (m, 3, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


_EMPTY = (np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3, 3)))


@dataclass(frozen=True)
class ChangeRecord:
    version: int
    vertex_ids: np.ndarray
    vertex_pos: np.ndarray
    face_removed: np.ndarray
    face_ids: np.ndarray
    face_vert: np.ndarray
    face_root: np.ndarray
    face_bary: np.ndarray

    @classmethod
    def empty(cls, version: int) -> "ChangeRecord":
        """A record that changes nothing. Its arrays have no rows and are shared by every empty record (a
        session that is not tearing makes one per pose sample)."""
        i, v, fv, b = _EMPTY
        return cls(version, i, v, i, i, fv, i, b)

    @property
    def is_empty(self) -> bool:
        return len(self.face_removed) == 0 and len(self.face_ids) == 0 and len(self.vertex_ids) == 0

    def vertex_capacity_needed(self) -> int:
        return int(self.vertex_ids.max()) + 1 if len(self.vertex_ids) else 0

    def face_capacity_needed(self) -> int:
        return int(self.face_ids.max()) + 1 if len(self.face_ids) else 0


def apply_topology(record: ChangeRecord, vertex_pos: np.ndarray, face_vert: np.ndarray,
                   face_alive: np.ndarray) -> None:
    """Apply ``record`` in place to arrays with enough capacity (see ``*_capacity_needed``)."""
    face_alive[record.face_removed] = False
    vertex_pos[record.vertex_ids] = record.vertex_pos
    face_vert[record.face_ids] = record.face_vert
    face_alive[record.face_ids] = True
