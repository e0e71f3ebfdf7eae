"""The first tear after start pays no JIT compile: warm-up compiles every signature the server uses."""

from __future__ import annotations

from lacero_protocol.gesture import load
from lacero_protocol.messages import Pose
from lacero_server.service import digest, frames
from lacero_server.service.server import default_tissue
from lacero_server.service.session import Session, SessionLimits
from lacero_server.mesh import tissue
from lacero_server.skin import pose
from lacero_server.softbody import kernels as soft_kernels
from lacero_server.softbody import particles
from lacero_server.tear import blade, engine, grid, kernels, plan
from lacero_server.tear.warmup import warm_up
from lacero_sim import gestures

ENTRY_POINTS = (digest.term_sum, kernels.plan_step, grid.grid_insert, grid.grid_query,
                blade.pieces_kernel, particles.decompose_kernel,
                soft_kernels.update_pairs, soft_kernels.tear_update, soft_kernels.physics_step, soft_kernels.blend,
                frames.moved_vertices, pose.pose_kernel, pose.skin_kernel, soft_kernels.follow_rest,
                tissue.skin_kernel, tissue.corner_kernel, tissue.corner_write_kernel, pose.max_distance,
                tissue.reserve_kernel, tissue.apply_kernel, engine.number_kernel, engine.commit_kernel,
                digest.change_kernel, plan.plan_tear, plan.plan_need)


def test_a_session_after_warm_up_compiles_nothing_new():
    warm_up()
    before = {f.__name__: len(f.signatures) for f in ENTRY_POINTS}
    for name, width in (("curved", 0.0), ("curved", 0.002), ("tear_and_grab", 0.0), ("probe", 0.0)):
        gesture = load(gestures.path(name))
        s = Session(f"w{width}", default_tissue, width, 0.02, lambda b: None, SessionLimits())
        s.submit(lambda s=s: s.admit("c"))
        try:
            for i, x in enumerate(gesture.samples):
                pose = Pose("c", i, 0.0, x.tool, x.p, x.q, x.active, gesture.tool.radius or 0.0)
                s.submit(lambda s=s, pose=pose: s.handle_pose(pose))
                s.submit(s._tick)  # a physics step after every pose, frames included
            s.submit(lambda s=s: s.place_collider("ball", (0.0, 0.0, 0.005), 0.01))
            for _ in range(20):
                s.submit(s._tick)
            s.submit(lambda s=s: s.set_physics("c", d=s.physics.d) if not s.torn else None)
            s.submit(s.snapshot)
            s.submit(lambda s=s: s.reset("c"))
            finished = []
            s.submit(lambda finished=finished: finished.append(True))
            s.stop()
            s.join_worker(30.0)
            assert finished, "the session's worker did not get through the gesture"
        finally:
            s.stop()
    assert {f.__name__: len(f.signatures) for f in ENTRY_POINTS} == before


def test_a_skinned_session_after_warm_up_compiles_nothing_new():
    import math

    from lacero_server.skin.glbio import load_skinned
    from meshcheck import shared_model

    make, skin = load_skinned(shared_model("rigged/CesiumMan.glb")).session_parts()
    warm_up()
    before = {f.__name__: len(f.signatures) for f in ENTRY_POINTS}
    s = Session("skin", make, 0.0, 0.6, lambda b: None, SessionLimits(), skin=skin)
    s.submit(lambda: s.admit("c"))
    try:
        s.submit(lambda: s.animate("play"))
        q = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))
        for i in range(20):
            s.submit(s._tick)
            s.submit(lambda i=i: s.handle_pose(Pose("c", i, 0.0, "scalpel", (-0.3 + 0.02 * i, 1.1, -0.3), q, True)))
        finished = []
        s.submit(lambda: finished.append(s.torn))
        s.stop()
        s.join_worker(30.0)
        assert finished == [True]
    finally:
        s.stop()
    assert {f.__name__: len(f.signatures) for f in ENTRY_POINTS} == before


def test_warm_up_leaves_trimesh_unimported():
    """trimesh takes 0.4 s to import: the server imports it when it first reads or writes a file, not to start."""
    import subprocess
    import sys

    code = ("import sys; from lacero_server.service import server; from lacero_server.tear.warmup import warm_up; "
            "warm_up(); print(sorted(m for m in sys.modules if m.split('.')[0] == 'trimesh'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_cached_kernel_is_compiled_again_when_a_kernel_it_calls_from_another_file_changes(tmp_path):
    """numba's cache holds a called kernel's code in its caller's cache, but checks only the caller's file:
    plan.flush_if_stale empties the caller's cache when a file it calls into is newer. Real kernels, real cache
    files, each run in a fresh process."""
    import os
    import subprocess
    import sys

    (tmp_path / "callee.py").write_text("from numba import njit\n\n\n@njit(cache=True)\ndef f():\n    return 1\n")
    (tmp_path / "caller.py").write_text("from numba import njit\n\nfrom callee import f\n\n\n@njit(cache=True)\n"
                                        "def g():\n    return f()\n")

    def run(flush: bool) -> str:
        code = ("import sys, callee, caller; from lacero_server.tear.plan import flush_if_stale; "
                f"flushed = flush_if_stale(caller.g, [callee.__file__]) if {flush} else None; "
                "print(caller.g(), flushed)")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path)] + sys.path))
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env,
                             cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip()

    assert run(True) == "1 False"  # nothing cached yet: nothing to flush
    assert run(True) == "1 False"  # cached, and the callee is older than the cache
    (tmp_path / "callee.py").write_text("from numba import njit\n\n\n@njit(cache=True)\ndef f():\n    return 2\n")
    assert run(False) == "1 None"  # numba alone runs the callee's old code, from the caller's cache
    assert run(True) == "2 True"
    assert run(True) == "2 False"
