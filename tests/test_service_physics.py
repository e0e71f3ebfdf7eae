"""The soft body over the network: grabber, probe and collider tools, physics controls, and frames, between a
real in-process server and clients on their own Zenoh sessions.

The mirror must equal the server through tears and deformation together: every delta and frame is checked by
its digest as it is applied, and the final states are compared bit for bit once the tissue is at rest.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from lacero_protocol import keys
from lacero_protocol.messages import Control, Frame, Particles, Physics, Pose
from lacero_protocol.mirror import Mirror
from lacero_server.tear.warmup import warm_up
from lacero_sim import gestures
from lacero_sim.client import ServerError
from lacero_sim.replay import Replayer, replay
from service_util import (BLADE, UPRIGHT, assert_mirror_equals_server, client_session, collect_deltas, drain_to,
                          lacero_client, pose, raw_error, running_server, stroke, wait_for, wait_idle)


@pytest.fixture(scope="module", autouse=True)
def _warm_kernels():
    warm_up()


def at_rest(session, timeout: float = 10.0) -> None:
    wait_for(lambda: not session.awake, timeout, f"session {session.id} to come to rest")
    wait_idle(session)


def tool_pose(client: str, seq: int, tool: str, p, active: bool = True, radius: float = 0.0) -> Pose:
    return Pose(client, seq, float(seq), tool, tuple(float(c) for c in p), (0.0, 0.0, 0.0, 1.0), active, radius)


def follow(replayer: Replayer, session, timeout: float = 10.0) -> None:
    """Apply updates until the mirror has everything the session has sent (read on its worker)."""
    seq = {}
    session.submit(lambda: seq.setdefault("seq", session.seq))
    wait_idle(session)
    drain_to(replayer, seq["seq"], timeout)


def lip_pair(session):
    """Two coincident vertices on the top surface at x = 0, y = 0 (the two lips of a tear along x), +y side
    first, decided by the faces around each."""
    m = session.mesh
    n = m.vertex_count
    p = session.soft.rest_v[:n]
    ids = np.flatnonzero((np.abs(p[:, 0]) < 1e-9) & (np.abs(p[:, 1]) < 1e-9) & (p[:, 2] > -1e-9)
                         & (session.soft.ref[:n] > 0))
    assert len(ids) == 2, f"expected one pair of lip vertices, got {ids}"
    faces = m.alive_faces()
    side = []
    for v in ids:
        f = faces[(m.face_vert[faces] == v).any(axis=1)]
        side.append(p[m.face_vert[f]].mean(axis=1)[:, 1].mean())
    return (ids[0], ids[1]) if side[0] > 0 else (ids[1], ids[0])


# -- the mirror through tears and deformation ---------------------------------------------------------------------


def test_tear_and_grab_gesture_mirror_equals_server(tmp_path):
    g = gestures.load("tear_and_grab")
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "tg", "hs") as c:
        c.join(None, 0.0, g.tool.blade_length, wait=10.0)
        session = srv.sessions["tg"]
        replayer, report = replay(c, g, Mirror(c.snapshot()), speed=1.0)
        at_rest(session)
        follow(replayer, session)
        scalpel = sum(1 for s in g.samples if s.active and s.tool == "scalpel")
        assert report["deltas"] == report["active_poses"] == scalpel
        assert report["frames"] > 20  # the lip was pulled open and sprang back
        assert report["mismatches"] == report["missing"] == report["resyncs"] == 0
        assert replayer.stats.frames == report["frames"]
        assert_mirror_equals_server(replayer.mirror, session)
        # at rest the final frame put every vertex back exactly where the tear left it (float32 of its rest)
        n = session.mesh.vertex_count
        ref = session.soft.ref[:n] > 0
        np.testing.assert_array_equal(replayer.mirror.positions[:n][ref],
                                      session.soft.rest_v[:n][ref].astype(np.float32))


def test_grabbed_lip_moves_and_the_other_lip_stays(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "lips", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["lips"]
        replayer = Replayer(c, Mirror(c.snapshot()))
        # through the whole 15 mm slab (the tip under its bottom), so the lips join only at the tear's ends
        poses = stroke("hs", np.linspace(-0.03, 0.03, 31), y=0.0, z=-0.0185)
        for p in poses:
            c.send_pose(p)
        c.send_pose(pose("hs", len(poses) + 1, (0.03, 0.0, 0.01), active=False))
        wait_for(lambda: session.seq >= len(poses), 10, "the tear's deltas")
        wait_idle(session)
        plus, minus = lip_pair(session)
        seq = len(poses) + 2
        grab_at = np.array([0.0, 0.0015, 0.0005])  # just off the +y lip: the grabber takes that side
        for k in range(46):  # 0.5 s at 90 Hz, 1 cm along +y
            c.send_pose(tool_pose("hs", seq, "grabber", grab_at + [0.0, 0.01 * k / 45, 0.0], radius=0.004))
            seq += 1
            time.sleep(1 / 90)
        time.sleep(0.3)
        wait_idle(session)
        rest = session.soft.rest_v
        moved_plus = np.linalg.norm(session.mesh.vertex_pos[plus] - rest[plus])
        moved_minus = np.linalg.norm(session.mesh.vertex_pos[minus] - rest[minus])
        assert moved_plus > 0.008, moved_plus  # the held lip followed the grabber
        assert moved_minus < 0.25 * moved_plus, (moved_plus, moved_minus)  # the other lip stayed
        follow(replayer, session)
        assert replayer.stats.mismatches == 0 and replayer.stats.frames > 10
        # the mirror shows the wound open: the two lips are apart by about the pull
        gap = np.linalg.norm(replayer.mirror.positions[plus] - replayer.mirror.positions[minus])
        assert gap > 0.006, gap
        c.send_pose(tool_pose("hs", seq, "grabber", grab_at + [0.0, 0.01, 0.0], active=False))
        at_rest(session)
        follow(replayer, session)
        assert_mirror_equals_server(replayer.mirror, session)
        assert np.linalg.norm(replayer.mirror.positions[plus] - replayer.mirror.positions[minus]) == 0.0


def test_a_session_at_rest_sends_no_frames(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "quiet", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["quiet"]
        assert not session.awake
        assert collect_deltas(c, 0, settle=0.5) == []
        # a probe pressed in, then lifted: frames while it moves, none after the tissue is at rest again
        for seq in range(1, 31):
            c.send_pose(tool_pose("hs", seq, "probe", (0.0, 0.0, 0.008 - 0.003 * min(seq, 15) / 15), radius=0.008))
            time.sleep(1 / 90)
        c.send_pose(tool_pose("hs", 31, "probe", (0.0, 0.0, 0.02), active=False))
        at_rest(session)
        got = collect_deltas(c, 1000, timeout=1.0, settle=0.2)
        assert got and all(isinstance(m, Frame) for m in got)
        assert collect_deltas(c, 0, settle=0.5) == []
        assert session.seq == got[-1].seq


# -- tools ----------------------------------------------------------------------------------------------------------


def test_probe_pushes_the_surface_in_and_it_springs_back(tmp_path):
    r = 0.008
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "probe", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["probe"]
        replayer = Replayer(c, Mirror(c.snapshot()))
        centre = np.array([0.0, 0.0, r - 0.004])  # pressed 4 mm into the top
        for seq in range(1, 91):
            c.send_pose(tool_pose("hs", seq, "probe", centre + [0, 0, 0.004 * max(0, 30 - seq) / 30], radius=r))
            time.sleep(1 / 90)
        wait_idle(session)
        pos = session.mesh.vertex_pos[: session.mesh.vertex_count]
        drawn = session.soft.ref[: len(pos)] > 0
        under = drawn & (np.linalg.norm(session.soft.rest_v[: len(pos)] - centre, axis=1) < r)
        assert under.sum() > 5
        assert pos[under, 2].max() < -0.001  # the dent is there
        inside = np.linalg.norm(pos[drawn] - centre, axis=1)
        assert inside.min() > r - 0.0015  # nothing is left deep inside the sphere
        c.send_pose(tool_pose("hs", 91, "probe", centre, active=False))
        at_rest(session)
        follow(replayer, session)
        assert replayer.stats.mismatches == 0
        assert_mirror_equals_server(replayer.mirror, session)
        n = session.mesh.vertex_count
        np.testing.assert_array_equal(session.mesh.vertex_pos[:n][drawn], session.soft.rest_v[:n][drawn])


@pytest.mark.parametrize("tool", ["grabber", "probe"])
def test_a_client_that_leaves_lets_go(tmp_path, tool):
    """A client that leaves while it holds the tissue (or presses it) can send no pose to let go: the leave lets
    go for it, and the tissue springs back to rest."""
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "let", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["let"]
        top = np.array([0.0, 0.0, 0.0005 if tool == "grabber" else 0.004])
        for seq in range(1, 41):
            lift = [0.0, 0.0, 0.015 * seq / 40] if tool == "grabber" else [0.0, 0.0, -0.006 * seq / 40]
            c.send_pose(tool_pose("hs", seq, tool, top + lift, radius=0.008 if tool == "probe" else 0.004))
            time.sleep(1 / 90)
        wait_idle(session)
        n = session.mesh.vertex_count
        drawn = session.soft.ref[:n] > 0
        moved = np.abs(session.mesh.vertex_pos[:n][drawn] - session.soft.rest_v[:n][drawn]).max()
        assert moved > 0.002, moved  # it holds the tissue
        c.control("leave")
        at_rest(session)
        assert not session.grabbers and not session.probes
        np.testing.assert_array_equal(session.mesh.vertex_pos[:n][drawn], session.soft.rest_v[:n][drawn])


def test_grab_in_the_air_holds_nothing_and_unknown_tools_change_nothing(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "air", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["air"]
        digest = session.digest
        for seq in range(1, 20):
            c.send_pose(tool_pose("hs", seq, "grabber", (0.0, 0.0, 0.05 + 0.001 * seq), radius=0.005))
        c.send_pose(Pose("hs", 20, 20.0, "hammer", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True))
        time.sleep(0.2)
        at_rest(session)
        assert session.digest == digest and session.seq == 0 and not session.soft.grabs


def test_collider_rests_in_the_tissue_and_its_removal_lets_it_spring_back(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "ball", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["ball"]
        replayer = Replayer(c, Mirror(c.snapshot()))
        ack = c.control("place_collider", name="ball", centre=(0.01, 0.0, 0.007), radius=0.01)
        assert ack.op == "place_collider"
        at_rest(session, timeout=15)
        follow(replayer, session)
        assert_mirror_equals_server(replayer.mirror, session)  # at rest under the ball, mirror exact
        pos = replayer.mirror.positions[: session.mesh.vertex_count]
        below = np.linalg.norm(session.soft.rest_v[: len(pos)] - [0.01, 0.0, 0.007], axis=1) < 0.01
        assert pos[below & (session.soft.ref[: len(pos)] > 0), 2].max() < -0.0015  # pressed in
        assert c.control("get_physics").colliders == 1
        err = pytest.raises(ServerError, c.control, "remove_collider", name="nosuch").value.error
        assert err.code == "unknown_collider"
        c.control("remove_collider", name="ball")
        at_rest(session, timeout=15)
        follow(replayer, session)
        assert_mirror_equals_server(replayer.mirror, session)
        n = session.mesh.vertex_count
        drawn = session.soft.ref[:n] > 0
        np.testing.assert_array_equal(replayer.mirror.positions[:n][drawn],
                                      session.soft.rest_v[:n][drawn].astype(np.float32))
        assert replayer.stats.mismatches == 0


def test_collider_cap(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "balls", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["balls"]
        cap = session.limits.max_colliders
        for i in range(cap):
            c.control("place_collider", name=f"b{i}", centre=(0.0, 0.0, 0.5), radius=0.001)
        err = pytest.raises(ServerError, c.control, "place_collider", name="one-more", centre=(0.0, 0.0, 0.5),
                            radius=0.001).value.error
        assert err.code == "collider_cap"
        c.control("place_collider", name="b0", centre=(0.0, 0.0, 0.6), radius=0.002)  # moving one is fine
        assert c.control("get_physics").colliders == cap


def test_colliders_and_probes_larger_than_the_limit_are_refused_and_large_ones_keep_the_session_serving(tmp_path):
    """A radius of 1e308 put every vertex at infinity (frames and snapshots that no client could decode), and one
    of 1000 m stretched the faces beyond the tear's grid, whose rebuild then failed on every step: the session
    sent no frame and answered no control. Radii over ten tissue sizes are refused now (nothing changes), and
    the grid takes coarser cells for faces stretched however far."""
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "big", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["big"]
        before = c.control("get_physics")
        for seq, radius in enumerate((1e308, 1000.0), start=1):
            err = pytest.raises(ServerError, c.control, "place_collider", name="big", centre=(0.0, 0.0, 0.0),
                                radius=radius).value.error
            assert err.code == "bad_physics" and "tissue sizes" in err.message
            assert c.control("get_physics") == before
            got = []
            session.submit(lambda: got.append(session.handle_pose(
                Pose("hs", seq, 1.0, "probe", (0.0, 0.0, 0.0), UPRIGHT, True, radius))))
            wait_for(lambda: got, 10, "the probe pose handled")
            assert got[0] is not None and got[0].code == "bad_pose" and "radius" in got[0].message
        # eight tissue sizes (1 m) is allowed: it flings the tissue a metre away, and the session goes on
        c.control("place_collider", name="big", centre=(0.0, 0.0, 0.0), radius=1.0)
        wait_for(lambda: float(np.abs(session.mesh.vertex_pos[: session.mesh.vertex_count]).max()) > 0.5, 15,
                 "the tissue pushed out")
        done = []
        session.submit(lambda: done.append(session._rebuild_grid()))  # what a tear after such a push does first
        wait_for(lambda: done, 10, "the grid rebuilt")
        assert np.isfinite(c.snapshot().positions).all()
        c.control("remove_collider", name="big")
        assert c.control("get_physics").colliders == 0


# -- physics controls -----------------------------------------------------------------------------------------------


def test_physics_parameters_are_set_and_answered_with_the_values_in_force(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "phys", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["phys"]
        first = c.control("get_physics")
        assert isinstance(first, Physics)
        assert (first.stiffness, first.damping, first.coupling, first.rate) == (1000.0, 40.0, 0.3, 90.0)
        assert first.d == pytest.approx(0.12 / 7.5)  # the default range: 0.133 of the largest extent
        assert first.particles == session.soft.particle_count > 10
        got = c.control("set_physics", stiffness=250.0, damping=12.0, coupling=0.8, rate=120.0)
        assert (got.stiffness, got.damping, got.coupling, got.rate, got.d) == (250.0, 12.0, 0.8, 120.0, first.d)
        assert session.soft.params.stiffness == 250.0 and session.physics.rate == 120.0
        for bad in (dict(stiffness=-1.0), dict(coupling=1.5), dict(rate=5.0), dict(d=0.0)):
            err = pytest.raises(ServerError, c.control, "set_physics", **bad).value.error
            assert err.code == "bad_physics" and next(iter(bad)) in err.message
            assert c.control("get_physics") == got  # nothing changed
        # a new range before the first tear decomposes afresh; after a tear it is refused
        finer = c.control("set_physics", d=0.008)
        assert finer.d == 0.008 and finer.particles > first.particles
        for p in stroke("hs", np.linspace(-0.02, 0.02, 11)):
            c.send_pose(p)
        wait_for(lambda: session.seq >= 11, 10, "the tear")
        err = pytest.raises(ServerError, c.control, "set_physics", d=0.02).value.error
        assert err.code == "bad_physics" and "reset" in err.message
        assert c.control("get_physics").d == 0.008
        c.control("reset")
        assert c.control("set_physics", d=0.02).d == 0.02


def test_join_with_a_particle_range_and_a_bad_one(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "fine", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0, d=0.01)
        assert c.control("get_physics").d == 0.01
        # 1e-160 m: finite and > 0, but the decomposition's cells numbered beyond any integer (a ZeroDivisionError
        # and an "internal" error on join; through set_physics, no reply and a d stored that nothing used)
        for d, sid in ((-1.0, "nope"), (1e-160, "tiny")):
            with lacero_client(z, sid, "hs") as bad:
                err = pytest.raises(ServerError, bad.join, None, 0.0, BLADE, wait=5.0, d=d).value.error
                assert err.code == "bad_physics" and sid not in srv.sessions
        before = c.control("get_physics")
        err = pytest.raises(ServerError, c.control, "set_physics", d=1e-170).value.error
        assert err.code == "bad_physics" and "too small" in err.message
        assert c.control("get_physics") == before


def test_a_mesh_name_too_long_for_the_file_system_is_a_bad_mesh(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "long", "hs") as c:
        name = str(tmp_path / ("x" * 300 + ".obj"))  # inside the mesh root; one name over the 255 bytes allowed
        err = pytest.raises(ServerError, c.join, name, 0.0, BLADE, wait=5.0).value.error
        assert err.code == "bad_mesh" and "long" not in srv.sessions


def test_particles_reply(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "parts", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["parts"]
        got = c.control("particles")
        assert isinstance(got, Particles)
        assert len(got.positions) == len(got.rest) == len(got.counts) == session.soft.particle_count
        np.testing.assert_array_equal(got.positions, got.rest)  # at rest
        members = session.soft.members()
        assert sorted(got.counts.tolist()) == sorted(len(m) for m in members.values())


def test_malformed_tool_controls_get_errors(tmp_path):
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "ctl", "hs") as c:
        c.join(None, 0.0, BLADE, wait=10.0)
        key = keys.control("ctl")
        for msg in (Control("hs", "place_collider", name="b", centre=(0.0, 0.0, 0.0)),
                    Control("hs", "remove_collider")):
            assert raw_error(z, key, msg.encode()).code == "bad_message"
        assert c.control("get_physics").colliders == 0


# -- tearing a deformed tissue ---------------------------------------------------------------------------------


def test_a_tear_finds_the_tissue_where_it_was_pulled_to(tmp_path):
    """The tear engine's face grid was built at rest; a grab lifts the surface 2 cm. A blade at the lifted
    surface must still find and cut it (the grid is searched with the drift as slack, and rebuilt when the
    drift grows), and the cut then follows the tissue back to rest."""
    from lacero_server.service.server import default_tissue
    from lacero_server.service.session import Session, SessionLimits

    sent = []
    blade = 0.006  # a short blade, so the blade's search box is far from where the faces were entered
    s = Session("lift", default_tissue, 0.0, blade, sent.append, SessionLimits())
    s.stop()
    s.join_worker()
    s.admit("g")
    s.admit("k")
    top = np.array([0.0, 0.0, 0.0005])
    s.handle_pose(tool_pose("g", 1, "grabber", top, radius=0.004))
    for k in range(1, 61):
        s.handle_pose(tool_pose("g", 1 + k, "grabber", top + [0, 0, 0.02 * min(k, 40) / 40], radius=0.004))
        s._tick()
    lifted = s.mesh.vertex_pos[: s.mesh.vertex_count]
    assert lifted[:, 2].max() > 0.015  # far beyond the grid cells its faces were entered in at rest
    # a short stroke right beside the held point, through the lifted surface (up there, not at z = 0)
    faces_before = s.mesh.face_count
    for i, x in enumerate(np.linspace(0.004, 0.012, 5)):
        z = float(lifted[np.argmin(np.linalg.norm(lifted[:, :2] - [x, 0.0], axis=1)), 2])
        s.handle_pose(pose("k", 100 + i, (x, 0.0003, z - 0.003)))
    assert s.mesh.face_count > faces_before and s.torn
    s.handle_pose(tool_pose("g", 200, "grabber", top, active=False))
    for _ in range(400):
        if not s.awake:
            break
        s._tick()
    assert not s.awake
    n = s.mesh.vertex_count
    drawn = s.soft.ref[:n] > 0
    np.testing.assert_array_equal(s.mesh.vertex_pos[:n][drawn], s.soft.rest_v[:n][drawn])
    # the whole history, applied by a mirror, ends on the server's state
    from lacero_protocol.messages import Snapshot, decode
    first = Session("lift0", default_tissue, 0.0, blade, lambda b: None, SessionLimits())
    first.stop()
    mirror = Mirror(first.snapshot())
    for data in sent:
        assert mirror.apply(decode(data, max_bytes=1 << 30))
    assert mirror.digest == s.digest and mirror.seq == s.seq
    assert isinstance(s.snapshot(), Snapshot)


def test_tear_while_the_tissue_is_held_over_zenoh(tmp_path):
    """Mixed: a second client tears across a region the first is holding stretched; both mirrors follow."""
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "mix", "holder") as a, \
            lacero_client(z, "mix", "surgeon") as b:
        a.join(None, 0.0, BLADE, wait=10.0)
        b.join(None, 0.0, BLADE, wait=10.0)
        session = srv.sessions["mix"]
        ra, rb = Replayer(a, Mirror(a.snapshot())), Replayer(b, Mirror(b.snapshot()))
        hold = np.array([0.0, 0.015, 0.0005])
        for k in range(45):
            a.send_pose(tool_pose("holder", k + 1, "grabber", hold + [0.0, 0.0, 0.01 * min(k, 30) / 30],
                                  radius=0.004))
            time.sleep(1 / 90)
        for i, x in enumerate(np.linspace(-0.03, 0.03, 31)):
            b.send_pose(pose("surgeon", i + 1, (x, 0.0, -0.019)))
            time.sleep(1 / 90)
        b.send_pose(pose("surgeon", 40, (0.03, 0.0, 0.01), active=False))
        a.send_pose(tool_pose("holder", 100, "grabber", hold, active=False))
        at_rest(session, timeout=15)
        follow(ra, session)
        follow(rb, session)
        assert session.torn and ra.stats.frames > 10 and rb.stats.deltas == 31
        assert ra.stats.mismatches == rb.stats.mismatches == 0
        assert_mirror_equals_server(ra.mirror, session)
        assert_mirror_equals_server(rb.mirror, session)
