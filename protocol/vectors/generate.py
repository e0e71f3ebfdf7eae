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
from lacero_protocol.messages import (IDENTITY, Ack, Control, Delta, Error, Join, Joined, Pose, Snapshot,
                                      SnapshotRequest)

HERE = Path(__file__).resolve().parent
_DTYPES = {"f4x3": "float32", "f4x6": "float32", "f4x9": "float32", "u4": "uint32", "u4x3": "uint32"}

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
    return {
        "join": Join("headset-1", None, 0.002, 0.02),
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
        "control_reset": Control("headset-1", "reset"),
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
