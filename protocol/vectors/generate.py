"""Regenerate the golden vectors: ``python protocol/vectors/generate.py`` (deterministic).

Each vector is ``NAME.json`` (a readable description: the message's fields, arrays as nested lists with
their dtype) and ``NAME.msgpack`` (its exact bytes). A client in another language proves conformance by
decoding every ``.msgpack`` to the fields in its ``.json`` and encoding the fields back to the same bytes.
``digest.json`` gives a small state and its digest, with each term.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from lacero_protocol import digest as dg
from lacero_protocol.messages import (IDENTITY, Ack, Animation, Control, Delta, Error, Frame, Join, Joined,
                                      Particles, Physics, Pose, Snapshot, SnapshotRequest, dequantise)

HERE = Path(__file__).resolve().parent
_DTYPES = {"f4x3": "float32", "f4x6": "float32", "f4x9": "float32", "u4": "uint32", "u4x3": "uint32",
           "u2x3": "uint16"}

POSITIONS = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.01, 0.01, -0.0025]], np.float32)
FACES = np.array([[0, 1, 2], [1, 3, 2]], np.uint32)
FACE_IDS = np.array([0, 1], np.uint32)
STATE_DIGEST = dg.full_digest(POSITIONS, FACE_IDS, FACES)


def vectors():
    translated = (1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.2, 0.0, 0.0, 0.0, 1.0)
    # a delta that cuts face 1 in two through a new vertex 4 on edge 1-3
    new_pos = np.array([[0.01, 0.005, -0.00125]], np.float32)
    after_faces = np.array([[1, 4, 2], [4, 3, 2]], np.uint32)
    d_after = dg.full_digest(np.concatenate([POSITIONS, new_pos]), np.array([0, 1, 2], np.uint32),
                             np.concatenate([FACES[:1], after_faces]))
    # a frame after the delta: vertex 3 pushed 2 mm down (quantised), vertex 4 dragged outside the box (exact)
    origin = (-0.01, -0.01, -0.0125)
    step = tuple(float(np.float32(s / 65535)) for s in (0.03, 0.03, 0.0275))
    q = np.array([[40000, 40000, 15000]], np.uint16)
    moved = dequantise(q, origin, step)
    outside = np.array([[0.01, 0.005, 0.05]], np.float32)
    framed = np.concatenate([POSITIONS, new_pos])
    framed[3], framed[4] = moved[0], outside[0]
    f_after = dg.full_digest(framed, np.array([0, 1, 2], np.uint32), np.concatenate([FACES[:1], after_faces]))
    # then a frame naming its slots 1 and 3 by a mask (bits 1 and 3 of byte 0)
    q_mask = np.array([[43690, 21845, 29789], [43000, 43000, 30000]], np.uint16)
    masked = framed.copy()
    masked[[1, 3]] = dequantise(q_mask, origin, step)
    m_after = dg.full_digest(masked, np.array([0, 1, 2], np.uint32), np.concatenate([FACES[:1], after_faces]))
    return {
        "join": Join("headset-1", None, 0.002, 0.02),
        "join_physics": Join("headset-1", None, 0.0, 0.02, d=0.016),
        "join_mesh": Join("headset-2", "models/liver.obj", 0.0, 0.025),
        "joined": Joined("demo", "headset-1", 0, 0, 0.002, 4, 2, IDENTITY),
        "snapshot_request": SnapshotRequest("headset-1"),
        "snapshot": Snapshot("demo", 0, 0, POSITIONS, FACE_IDS, FACES, STATE_DIGEST, IDENTITY),
        "snapshot_uv": Snapshot("demo", 0, 0, POSITIONS, FACE_IDS, FACES, STATE_DIGEST, IDENTITY,
                                face_uv=POSITIONS[FACES][:, :, :2].reshape(2, 6) * 100.0),
        "pose": Pose("headset-1", 7, 1765584000.25, "scalpel", (0.005, 0.005, -0.004),
                     (0.7071068, 0.0, 0.0, 0.7071068), True),
        "pose_inactive": Pose("headset-1", 8, 1765584000.261, "scalpel", (0.005, 0.005, 0.01),
                              (0.0, 0.0, 0.0, 1.0), False),
        "delta": Delta("demo", 1, 0, 1, np.array([4], np.uint32), new_pos, np.array([1], np.uint32),
                       np.array([1, 2], np.uint32), after_faces, np.zeros(0, np.uint32), np.zeros((0, 3), np.float32),
                       d_after, "headset-1", 7, 1765584000.25, 180),
        "delta_empty": Delta("demo", 2, 1, 1, np.zeros(0, np.uint32), np.zeros((0, 3), np.float32),
                             np.zeros(0, np.uint32), np.zeros(0, np.uint32), np.zeros((0, 3), np.uint32),
                             np.zeros(0, np.uint32), np.zeros((0, 3), np.float32), d_after, "headset-1", 9,
                             1765584000.272, 95),
        "pose_grabber": Pose("headset-1", 12, 1765584001.0, "grabber", (0.0, 0.005, 0.001), (0.0, 0.0, 0.0, 1.0),
                             True, radius=0.005),
        "pose_probe": Pose("headset-1", 13, 1765584001.011, "probe", (0.005, 0.005, 0.006), (0.0, 0.0, 0.0, 1.0),
                           True, radius=0.008),
        "frame": Frame("demo", 3, 2, 1, 0.5, origin, step, np.array([3], np.uint32), b"", q,
                       np.array([4], np.uint32), outside, f_after),
        "frame_mask": Frame("demo", 4, 3, 1, 0.511, origin, step, np.zeros(0, np.uint32), bytes([0b00001010]),
                            q_mask, np.zeros(0, np.uint32), np.zeros((0, 3), np.float32), m_after),
        "control_reset": Control("headset-1", "reset"),
        "control_physics": Control("headset-1", "set_physics", stiffness=300.0, damping=15.0, coupling=0.6),
        "control_collider": Control("headset-1", "place_collider", name="ball", centre=(0.005, 0.005, 0.012),
                                    radius=0.01),
        "control_play": Control("headset-1", "play", clip="walk", loop=True),
        "control_seek": Control("headset-1", "seek", time=0.75),
        "animation": Animation("demo", "walk", "walk\nrun", 0.75, 2.0, True, True, 12),
        "physics": Physics("demo", 300.0, 15.0, 0.6, 0.016, 90.0, 83, 1, 3),
        "particles": Particles("demo", 3, POSITIONS[:2] + np.float32(0.001), POSITIONS[:2],
                               np.array([3, 2], np.uint32)),
        "control_transform": Control("headset-1", "set_transform", translated),
        "ack": Ack("demo", "reset", 3, 2),
        "error": Error("unknown_session", "no session 'x' on this server", "lacero/v1/session/x/snapshot"),
    }


def describe(msg) -> dict:
    out = {"v": 1, "kind": msg.KIND}
    for name, ftype in msg.FIELDS:
        value = getattr(msg, name)
        if ftype in _DTYPES:
            out[name] = {"dtype": _DTYPES[ftype] + " little-endian", "rows": np.asarray(value).tolist()}
        elif isinstance(value, bytes):
            out[name] = {"bytes_hex": value.hex()}
        elif isinstance(value, tuple):
            out[name] = list(value)
        elif name == "digest":
            out[name] = {"uint64": value, "hex": f"{value:016x}"}
        else:
            out[name] = value
    return out


def digest_vector() -> dict:
    vt = dg.vertex_terms(np.arange(len(POSITIONS)), POSITIONS)
    ft = dg.face_terms(FACE_IDS, FACES)
    return {
        "positions_float32": POSITIONS.tolist(),
        "positions_bits_hex": [[f"{b:08x}" for b in row] for row in POSITIONS.view("<u4")],
        "face_ids": FACE_IDS.tolist(),
        "faces": FACES.tolist(),
        "vertex_terms_hex": [f"{int(t):016x}" for t in vt],
        "face_terms_hex": [f"{int(t):016x}" for t in ft],
        "digest_hex": f"{STATE_DIGEST:016x}",
    }


def write(out: Path = HERE) -> None:
    for name, msg in vectors().items():
        (out / f"{name}.msgpack").write_bytes(msg.encode())
        (out / f"{name}.json").write_text(json.dumps(describe(msg), indent=1) + "\n")
    (out / "digest.json").write_text(json.dumps(digest_vector(), indent=1) + "\n")


if __name__ == "__main__":
    write(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
