"""Skinned models in a session: the clip player's control messages, posed frames, and tears while the model
walks, between a real in-process server and a client on its own Zenoh session."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from lacero_protocol.messages import Animation, Pose
from lacero_protocol.mirror import Mirror
from lacero_server.skin.reference import joint_matrices_reference, skin_reference
from lacero_server.tear.warmup import warm_up
from lacero_sim.client import ServerError
from lacero_sim.replay import Replayer
from meshcheck import shared_model
from service_util import (assert_mirror_equals_server, client_session, drain_to, lacero_client, running_server,
                          wait_for, wait_idle)

#: the blade along +z (q turns the tool's +y into +z), 0.6 m: through CesiumMan's torso front to back
ALONG_Z = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))


@pytest.fixture(scope="module", autouse=True)
def _warm_kernels():
    warm_up()


@pytest.fixture
def cesium():
    return shared_model("rigged/CesiumMan.glb")


def settle(replayer: Replayer, session, timeout: float = 15.0) -> None:
    wait_for(lambda: not session.awake, timeout, "the session to come to rest")
    seq = {}
    session.submit(lambda: seq.setdefault("seq", session.seq))
    wait_idle(session)
    drain_to(replayer, seq["seq"], timeout)


def test_clip_player_controls(tmp_path, cesium):
    with running_server(cesium.parent) as (srv, ep), client_session(ep) as z, lacero_client(z, "walk", "hs") as c:
        c.join(str(cesium), 0.0, 0.6, wait=10.0)
        initial = c.snapshot()
        first = c.control("get_animation")
        assert isinstance(first, Animation)
        assert (first.clips, first.time, first.playing, first.loop) == (first.clip, 0.0, False, True)
        assert first.duration == pytest.approx(2.0)
        playing = c.control("play", loop=False)
        assert playing.playing and not playing.loop
        time.sleep(0.3)
        paused = c.control("pause")
        assert not paused.playing and 0.1 < paused.time < 1.0
        assert c.control("seek", time=9.0).time == pytest.approx(2.0)  # clamped to the clip
        assert c.control("seek", time=-1.0).time == 0.0
        err = pytest.raises(ServerError, c.control, "play", clip="dance").value.error
        assert err.code == "unknown_clip" and first.clip in err.message
        # without looping the clip stops at its end
        c.control("seek", time=1.9)
        c.control("play")
        wait_for(lambda: not srv.sessions["walk"].skinned.state.playing, 5, "the clip to end")
        assert c.control("get_animation").time == pytest.approx(2.0)
        # a reset puts the model back in its rest pose, its clip player paused at the start
        c.control("play")
        c.control("reset")
        after = c.control("get_animation")
        assert (after.playing, after.time) == (False, 0.0)
        session = srv.sessions["walk"]
        wait_for(lambda: not session.awake, 10, "the reset tissue to rest")
        wait_idle(session)
        np.testing.assert_array_equal(c.snapshot().positions, initial.positions)  # the rest pose, bit for bit
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "flat", "hs") as c:
        c.join(None, 0.0, 0.02, wait=10.0)
        err = pytest.raises(ServerError, c.control, "play").value.error
        assert err.code == "not_animated"


def test_frames_while_walking_and_a_tear_while_it_walks(cesium):
    with running_server(cesium.parent) as (srv, ep), client_session(ep) as z, lacero_client(z, "walk", "hs") as c:
        c.join(str(cesium), 0.0, 0.6, wait=10.0)
        session = srv.sessions["walk"]
        r = Replayer(c, Mirror(c.snapshot()))
        c.control("play")
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 1.0:
            r.drain(block_until=time.perf_counter() + 0.05)
        assert r.stats.frames > 45 and r.stats.mismatches == 0
        assert np.mean(r.stats.frame_bytes) <= 20_000  # 16-bit positions of every welded vertex fit
        # a horizontal cut across the chest, while it walks
        for i in range(45):
            x = -0.3 + 0.55 * i / 44
            c.send_pose(Pose("hs", i + 1, float(i), "scalpel", (x, 1.1, -0.3), ALONG_Z, True))
            r.drain(block_until=time.perf_counter() + 1 / 90)
        c.send_pose(Pose("hs", 50, 50.0, "scalpel", (0.3, 1.1, -0.3), ALONG_Z, False))
        wait_for(lambda: session.seq > 0 and session.torn, 5, "the tear")
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 0.5:
            r.drain(block_until=time.perf_counter() + 0.05)
        c.control("pause")
        settle(r, session)
        assert r.stats.mismatches == 0 and r.stats.deltas == 45
        assert_mirror_equals_server(r.mirror, session)
        # the torn model keeps animating without cracks: at any time its posed vertices are a reference linear
        # blend skinning of the torn rest mesh
        sk = session.skinned
        n = session.mesh.vertex_count
        model = sk.model
        size = np.ptp(session.mesh.vertex_pos[:n][session.soft.ref[:n] > 0], axis=0).max()
        for t in (0.0, 0.61, 1.3, 1.99):
            got = sk.pose_at(t)
            want = skin_reference(sk.rest[:n], sk.joints[:n], sk.weights[:n], joint_matrices_reference(model, 0, t))
            drawn = session.soft.ref[:n] > 0
            assert np.abs(got[drawn] - want[drawn]).max() <= 1e-5 * size
        # influences: at most 4, summing to 1, on every drawn vertex, new ones included
        drawn = session.soft.ref[:n] > 0
        np.testing.assert_allclose(sk.weights[:n][drawn].sum(axis=1), 1.0, atol=1e-9)
        assert n > len(np.unique(model.positions, axis=0))  # the tear made vertices
        assert ((sk.weights[:n] > 0).sum(axis=1) <= 4).all()
        # torn in pose A, posed at B, back at A: the same positions
        a = sk.pose_at(0.4).copy()
        sk.pose_at(1.7)
        np.testing.assert_array_equal(sk.pose_at(0.4), a)


def test_choosing_between_clips(tmp_path, cesium):
    """A model with two clips (the file's walk, and a copy named 'walk-twice' at double speed): play picks a
    clip by name and starts it from its beginning; the reply lists both."""
    import copy

    import pygltflib

    g = pygltflib.GLTF2().load(str(cesium))
    twice = copy.deepcopy(g.animations[0])
    twice.name = "walk-twice"
    g.animations[0].name = "walk"
    g.animations.append(twice)
    # the copy's samplers keep the same key values but read a halved copy of the key times
    times = {s.input for s in twice.samplers}
    blob = bytearray(g.binary_blob())
    remap = {}
    for acc_index in sorted(times):
        acc = g.accessors[acc_index]
        view = g.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        t = np.frombuffer(bytes(blob[start: start + 4 * acc.count]), "<f4") / 2
        blob += b"\0" * (-len(blob) % 4)
        g.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=4 * acc.count))
        blob += t.astype("<f4").tobytes()
        new = copy.deepcopy(acc)
        new.bufferView, new.byteOffset = len(g.bufferViews) - 1, 0
        new.min, new.max = [float(t.min())], [float(t.max())]
        g.accessors.append(new)
        remap[acc_index] = len(g.accessors) - 1
    for s in twice.samplers:
        s.input = remap[s.input]
    g.buffers[0].byteLength = len(blob)
    g.set_binary_blob(bytes(blob))
    path = tmp_path / "two_clips.glb"
    g.save_binary(str(path))
    with running_server(tmp_path) as (srv, ep), client_session(ep) as z, lacero_client(z, "two", "hs") as c:
        c.join(str(path), 0.0, 0.6, wait=10.0)
        first = c.control("get_animation")
        assert first.clips.split("\n") == ["walk", "walk-twice"] and first.clip == "walk"
        c.control("seek", time=0.5)
        other = c.control("play", clip="walk-twice")
        assert other.clip == "walk-twice" and other.duration == pytest.approx(first.duration / 2)
        assert other.time < 0.1  # another clip starts from its beginning
        again = c.control("play", clip="walk-twice")
        assert again.time >= other.time  # the same clip carries on
        c.control("pause")
