"""Geometric tolerances, all relative to the size of the mesh.

A 10 cm organ and a 274-unit scan must tear alike, so no tolerance is an absolute length. Every value here
is derived from the largest extent of the mesh's bounding box when the mesh is loaded, and the hard snap cap
stays below 0.001 of that extent, as the tear contract promises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

#: The snap distance never exceeds this fraction of the mesh's largest extent.
SNAP_CAP_FRACTION = 9.0e-4
#: The tear contract's bound: no snap reaches this fraction of the extent.
SNAP_LIMIT_FRACTION = 1.0e-3


@dataclass(frozen=True)
class Tolerances:
    """Lengths in mesh units used by the tear kernels.

    Attributes:
        extent: largest extent of the mesh's bounding box.
        snap_base: a crossing closer than this to a vertex or edge always snaps to it.
        snap_rel: a crossing closer than this fraction of the local edge length snaps, up to ``snap_cap``.
        snap_cap: hard upper bound of any snap distance (below 0.001 of ``extent``).
        plane: a vertex closer than this to a cut plane counts as lying on it.
        motion: a blade whose ends both move less than this between samples sweeps nothing.
    """

    extent: float
    snap_base: float
    snap_rel: float
    snap_cap: float
    plane: float
    motion: float

    @classmethod
    def for_extent(cls, extent: float) -> "Tolerances":
        if not extent > 0.0:
            raise ValueError(f"extent must be positive, got {extent!r}")
        return cls(
            extent=float(extent),
            snap_base=2.0e-4 * extent,
            snap_rel=0.03,
            snap_cap=SNAP_CAP_FRACTION * extent,
            plane=SNAP_CAP_FRACTION * extent,
            motion=1.0e-6 * extent,
        )

    def scaled(self, snap: float, plane: float, rel: float) -> "Tolerances":
        """These tolerances with ``snap_base`` and ``snap_cap`` times ``snap``, ``plane`` times ``plane`` and
        ``snap_rel`` times ``rel`` (all > 0); the snap cap must stay under 0.001 of the extent."""
        if not all(0.0 < f < math.inf for f in (snap, plane, rel)):
            raise ValueError(f"factors must be positive and finite, got {snap!r}, {plane!r}, {rel!r}")
        if not self.snap_cap * snap < SNAP_LIMIT_FRACTION * self.extent:
            raise ValueError(f"a snap cap {snap!r} times {self.snap_cap!r} would reach 0.001 of the extent")
        return replace(self, snap_base=self.snap_base * snap, snap_cap=self.snap_cap * snap,
                       snap_rel=self.snap_rel * rel, plane=self.plane * plane)

    def widest_snap_factor(self) -> float:
        """The largest ``snap`` factor :meth:`scaled` is given here: 0.999 of the way to the contract's bound."""
        return 0.999 * SNAP_LIMIT_FRACTION * self.extent / self.snap_cap

    def finer(self, factor: float) -> "Tolerances":
        """These tolerances with every snap distance (``snap_base``, ``snap_rel``, ``snap_cap``, ``plane``) times
        ``factor`` (0 < factor <= 1): a tear step that would leave a sliver is planned again with these."""
        if not 0.0 < factor <= 1.0:
            raise ValueError(f"factor must be in (0, 1], got {factor!r}")
        return replace(self, snap_base=self.snap_base * factor, snap_rel=self.snap_rel * factor,
                       snap_cap=self.snap_cap * factor, plane=self.plane * factor)
