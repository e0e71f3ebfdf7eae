"""A session's skinned tissue: its rest mesh, its influences, its clip player, and the posed positions.

The tissue's :class:`TissueMesh` always holds the mesh as drawn (posed, plus any soft-body deformation), so a
tear cuts what the user sees. Beside it this keeps, per vertex slot, the rest position in the skinned mesh's
own frame and the (at most 4) skin influences. A tear's new vertices get their rest position from the
record's barycentric coordinates over the rest positions of their root face's corners (crossings found on the
posed mesh, applied to the rest mesh) and their influences from the tissue, which keeps them per vertex (those
the record interpolated at a new vertex's first corner: 4 strongest, renormalised), so the torn model keeps
animating without cracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lacero_protocol.change import ChangeRecord

from ..mesh.tissue import TissueMesh
from .gltf import SkinnedModel
from .pose import Skeleton, max_distance, skin_kernel


@dataclass
class ClipState:
    """What the session's clip player is doing."""

    clip: int = 0
    time: float = 0.0
    playing: bool = False
    loop: bool = True
    speed: float = 1.0


class SkinnedTissue:
    """Rest mesh, influences and clip player of a skinned :class:`TissueMesh` (placed in the world frame)."""

    def __init__(self, model: SkinnedModel, mesh: TissueMesh, placement: np.ndarray):
        self.model = model
        self.skeleton = Skeleton(model)
        self.mesh = mesh
        n = mesh.vertex_count
        inv = np.linalg.inv(placement)
        cap = mesh.vertex_capacity
        self.rest = np.zeros((cap, 3))
        self.rest[:n] = mesh.vertex_pos[:n] @ inv[:3, :3].T + inv[:3, 3]
        self.joints = np.zeros((cap, 4), np.int32)
        self.weights = np.zeros((cap, 4))
        self._influences_from_mesh(np.arange(n))
        self.state = ClipState(playing=False)
        self._posed = np.zeros((cap, 3))
        self._posed[:n] = mesh.vertex_pos[:n]
        self._marked = self._posed.copy()  # the pose when the tear engine's grid was last built
        self.drift = 0.0  # how far the pose has moved any vertex since

    @property
    def clip_names(self) -> list[str]:
        return [c.name for c in self.model.clips]

    @property
    def duration(self) -> float:
        return self.model.clips[self.state.clip].duration if self.model.clips else 0.0

    def _grow(self, cap: int) -> None:
        for name in ("rest", "joints", "weights", "_posed", "_marked"):
            old = getattr(self, name)
            if len(old) < cap:
                new = np.zeros((cap,) + old.shape[1:], old.dtype)
                new[: len(old)] = old
                setattr(self, name, new)

    def _influences_from_mesh(self, slots: np.ndarray) -> None:
        """The influences of vertex ``slots``, as the tissue keeps them per vertex."""
        joints, weights = self.mesh.skin_influences()
        self.joints[slots] = np.rint(joints[slots]).astype(np.int32)
        self.weights[slots] = weights[slots]

    def after_tear(self, record: ChangeRecord, root_corners: np.ndarray) -> None:
        """Rest positions and influences of the record's new vertices (call after the mesh applied it)."""
        if not len(record.vertex_ids):
            return
        self._grow(self.mesh.vertex_capacity)
        first = int(record.vertex_ids.min())
        fv = record.face_vert.ravel()
        rows = np.flatnonzero(fv >= first)
        slots, pick = np.unique(fv[rows], return_index=True)  # each new vertex at its first corner
        rows = rows[pick]
        face, corner = rows // 3, rows % 3
        bary = record.face_bary[face, corner]  # (k, 3) over the root face's corners
        self.rest[slots] = np.einsum("kr,krx->kx", bary, self.rest[root_corners[face]])
        self._influences_from_mesh(slots)
        self._posed[slots] = self._marked[slots] = self.mesh.vertex_pos[slots]  # entered in the grid where they are

    def pose_at(self, t: float) -> np.ndarray:
        """Posed positions (world frame) of every vertex slot at time ``t`` of the current clip."""
        n = self.mesh.vertex_count
        self._grow(self.mesh.vertex_capacity)
        clip = self.state.clip if self.model.clips else None
        mats = self.skeleton.pose(clip, t)
        skin_kernel(self.rest[:n], self.joints[:n], self.weights[:n], mats, self._posed[:n])
        self.drift = max(self.drift, max_distance(self._posed, self._marked, n))
        return self._posed[:n]

    def mark_grid(self) -> None:
        """The tear engine's grid was built from the current pose: measure drift from here."""
        n = self.mesh.vertex_count
        self._grow(self.mesh.vertex_capacity)
        self._marked[:n] = self._posed[:n]
        self.drift = 0.0

    def advance(self, dt: float) -> bool:
        """Move the clip player on by ``dt`` (if playing); returns whether the pose changed."""
        s = self.state
        if not s.playing or not self.model.clips:
            return False
        d = self.duration
        t = s.time + s.speed * dt
        if d <= 0:
            t = 0.0
        elif s.loop:
            t = t % d
        elif t >= d:
            t, s.playing = d, False
        s.time = t
        return True
