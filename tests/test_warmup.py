"""The first tear after start pays no JIT compile: warm-up compiles every signature the server uses."""

from __future__ import annotations

from lacero_protocol.gesture import load
from lacero_protocol.messages import Pose
from lacero_server.service import digest
from lacero_server.service.server import default_tissue
from lacero_server.service.session import Session, SessionLimits
from lacero_server.tear import blade, grid, kernels
from lacero_server.tear.warmup import warm_up
from lacero_sim import gestures

ENTRY_POINTS = (digest.term_sum, kernels.plan_step, grid.grid_insert, grid.grid_query,
                blade.pieces_kernel)


def test_a_session_after_warm_up_compiles_nothing_new():
    warm_up()
    before = {f.__name__: len(f.signatures) for f in ENTRY_POINTS}
    gesture = load(gestures.path("curved"))
    for width in (0.0, 0.002):
        s = Session(f"w{width}", default_tissue, width, 0.02, lambda b: None, SessionLimits())
        try:
            for i, x in enumerate(gesture.samples):
                s.handle_pose(Pose("c", i, 0.0, x.tool, x.p, x.q, x.active))
            s.snapshot()
            s.reset("c")
        finally:
            s.stop()
    assert {f.__name__: len(f.signatures) for f in ENTRY_POINTS} == before
