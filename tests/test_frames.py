"""Frames on the server side: which vertices go into one, how they are quantised, and the digest they carry."""

from __future__ import annotations

import numpy as np

from lacero_protocol import digest as dg
from lacero_protocol.messages import Frame, Snapshot, decode
from lacero_protocol.mirror import Mirror
from lacero_server.service.frames import QMAX, THRESHOLD, FrameEncoder


def _encoder(n=50, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.05, 0.05, (n, 3))
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    return FrameEncoder(lo, hi, pos.astype(np.float32)), pos, np.ones(n, np.int32)


def _frame(enc, n, pos, ref, final=False, seq=1):
    out = enc.encode(n, pos, ref, final)
    if out is None:
        return None, 0
    ids, mask, q, xi, xp, change = out
    return Frame("s", seq, seq - 1, 0, 0.0, enc.origin, enc.step, ids, mask, q, xi, xp, 0), change


def test_threshold_and_quantisation():
    enc, pos, ref = _encoder()
    n = len(pos)
    moved = pos.copy()
    moved[3, 0] += 0.9 * THRESHOLD  # not enough
    moved[7, 1] += 1.1 * THRESHOLD  # enough
    moved[9] += [0.0, 0.0, -0.002]
    frame, _ = _frame(enc, n, moved, ref)
    assert frame.slots().tolist() == [7, 9]
    got = frame.positions()
    # each axis within half a step of where it is, and exactly the protocol's dequantisation
    assert (np.abs(got - moved[[7, 9]]) <= np.array(enc.step) / 2 + 1e-12).all()
    assert np.array_equal(enc.sent32[[7, 9]], got)
    assert all(np.float32(s) == s for s in enc.step)  # float32 steps: the product is exact in float64
    # nothing moved since: no frame; a vertex no face draws is never sent
    assert enc.encode(n, moved, ref) is None
    moved[11] += 0.01
    ref[11] = 0
    assert enc.encode(n, moved, ref) is None


def test_outside_the_box_goes_exact_and_the_mask_is_used_when_smaller():
    enc, pos, ref = _encoder(n=64)
    n = len(pos)
    moved = pos + 0.001
    moved[5] = [1.0, 1.0, 1.0]  # dragged far outside the box
    frame, _ = _frame(enc, n, moved, ref)
    assert frame.exact_ids.tolist() == [5] and np.array_equal(frame.exact_pos[0], np.float32([1.0, 1.0, 1.0]))
    assert len(frame.ids) == 0 and len(frame.mask) == 8  # 63 slots: a mask of 8 bytes beats 252 bytes of ids
    assert frame.slots().tolist() == [i for i in range(n) if i != 5]
    assert (frame.q <= QMAX).all()


def test_final_frame_is_exact_and_the_digest_follows_frames():
    enc, pos, ref = _encoder()
    n = len(pos)
    p32 = pos.astype(np.float32)
    snap = Snapshot("s", 0, 0, p32, np.zeros(0, np.uint32), np.zeros((0, 3), np.uint32),
                    dg.full_digest(p32, np.zeros(0), np.zeros((0, 3))), tuple(np.eye(4).ravel()))
    mirror = Mirror(snap)
    digest = snap.digest
    rng = np.random.default_rng(1)
    cur = pos.copy()
    seq = 1
    for _ in range(5):
        cur = cur + rng.normal(0, 0.001, cur.shape)
        frame, change = _frame(enc, n, cur, ref, seq=seq)
        digest = dg.add(digest, change)
        frame = decode(Frame(**{**frame.__dict__, "digest": digest}).encode())
        assert mirror.apply(frame)
        seq += 1
    cur = pos.copy()  # back at rest: the final frame sends every drawn vertex whose value still differs
    frame, change = _frame(enc, n, cur, ref, final=True, seq=seq)
    digest = dg.add(digest, change)
    assert mirror.apply(decode(Frame(**{**frame.__dict__, "digest": digest}).encode()))
    assert np.array_equal(mirror.positions[:n], p32)
    assert digest == snap.digest == mirror.full_digest()
    assert enc.encode(n, cur, ref, final=True) is None
