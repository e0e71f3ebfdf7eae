"""Protocol v1: golden vectors both ways, round trips, malformed input, the digest and the mirror."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from lacero_protocol import digest as dg
from lacero_protocol import messages as M
from lacero_protocol.mirror import Mirror

VECTORS = Path(__file__).resolve().parents[1] / "protocol" / "vectors"
NAMES = sorted(p.stem for p in VECTORS.glob("*.msgpack"))
_ARRAY_DTYPES = {"f4x3": np.float32, "f4x6": np.float32, "f4x9": np.float32, "u4": np.uint32, "u4x3": np.uint32,
                 "u2x3": np.uint16}
_COLS = {"f4x3": 3, "f4x6": 6, "f4x9": 9, "u4x3": 3, "u2x3": 3}


def from_description(desc: dict) -> M.Message:
    """Build a message from its JSON description, independently of decode()."""
    cls = M._KINDS[desc["kind"]]
    values = {}
    for name, ftype in cls.FIELDS:
        v = desc[name]
        if ftype in _ARRAY_DTYPES:
            arr = np.array(v["rows"], dtype=_ARRAY_DTYPES[ftype])
            cols = _COLS.get(ftype, 0)
            values[name] = arr.reshape(-1, cols) if cols else arr.reshape(-1)
        elif name == "digest":
            values[name] = v["uint64"]
        elif ftype == "bin":
            values[name] = bytes.fromhex(v["bytes_hex"])
        elif isinstance(v, list):
            values[name] = tuple(v)
        else:
            values[name] = v
    return cls(**values)


def same(a: M.Message, b: M.Message) -> bool:
    if type(a) is not type(b):
        return False
    for name, _ in a.FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not np.array_equal(np.asarray(x), np.asarray(y)):
                return False
        elif x != y:
            return False
    return True


def test_every_message_kind_has_a_vector():
    kinds = {json.loads((VECTORS / f"{n}.json").read_text())["kind"] for n in NAMES}
    assert kinds == set(M._KINDS)


@pytest.mark.parametrize("name", NAMES)
def test_golden_vector_decodes_to_its_description(name):
    data = (VECTORS / f"{name}.msgpack").read_bytes()
    desc = json.loads((VECTORS / f"{name}.json").read_text())
    assert same(M.decode(data), from_description(desc))


@pytest.mark.parametrize("name", NAMES)
def test_golden_vector_description_encodes_to_its_bytes(name):
    desc = json.loads((VECTORS / f"{name}.json").read_text())
    assert from_description(desc).encode() == (VECTORS / f"{name}.msgpack").read_bytes()


def test_vectors_are_what_the_generator_makes(tmp_path):
    subprocess.run([sys.executable, str(VECTORS / "generate.py"), str(tmp_path)], check=True)
    for p in VECTORS.iterdir():
        if p.suffix in (".json", ".msgpack"):
            assert (tmp_path / p.name).read_bytes() == p.read_bytes(), p.name


def test_digest_vector_and_the_golden_delta_update():
    d = json.loads((VECTORS / "digest.json").read_text())
    pos = np.array(d["positions_float32"], np.float32)
    terms_v = dg.vertex_terms(np.arange(len(pos)), pos)
    assert [f"{int(t):016x}" for t in terms_v] == d["vertex_terms_hex"]
    assert f"{dg.full_digest(pos, np.array(d['face_ids']), np.array(d['faces'])):016x}" == d["digest_hex"]
    snap = M.decode((VECTORS / "snapshot.msgpack").read_bytes())
    mirror = Mirror(snap)
    assert mirror.apply(M.decode((VECTORS / "delta.msgpack").read_bytes()))
    assert mirror.digest == mirror.full_digest()
    assert mirror.apply(M.decode((VECTORS / "delta_empty.msgpack").read_bytes()))
    frame = M.decode((VECTORS / "frame.msgpack").read_bytes())
    assert mirror.apply(frame)
    assert mirror.digest == mirror.full_digest()
    # the dequantisation rule, written out: float32(origin + q * step) in float64
    expect = [np.float32(o + float(q) * s) for o, q, s in zip(frame.origin, frame.q[0], frame.step)]
    assert mirror.positions[3].tolist() == [float(x) for x in expect]
    assert mirror.positions[4].tolist() == frame.exact_pos[0].tolist()
    masked = M.decode((VECTORS / "frame_mask.msgpack").read_bytes())
    assert masked.slots().tolist() == [1, 3]
    assert mirror.apply(masked)
    assert mirror.digest == mirror.full_digest()


def test_frame_quantisation_is_exact_for_float32_steps():
    """q * step is exact in float64 when step is a float32 number, so any language gets the same float32."""
    rng = np.random.default_rng(3)
    step = np.float32(0.3 / 65535)
    q = rng.integers(0, 65536, 1000)
    from fractions import Fraction
    for qi in q[:50]:
        assert Fraction(float(qi) * float(step)) == Fraction(int(qi)) * Fraction(float(step))
    got = M.dequantise(q.reshape(-1, 1).repeat(3, 1).astype(np.uint16), (-0.1, 0.0, 0.1), (float(step),) * 3)
    assert got.dtype == np.float32 and np.isfinite(got).all()


def test_mirror_refuses_a_frame_that_does_not_fit_and_changes_nothing():
    snap = M.decode((VECTORS / "snapshot.msgpack").read_bytes())
    frame = M.decode((VECTORS / "frame.msgpack").read_bytes())
    mirror = Mirror(snap)
    before = (mirror.digest, mirror.positions.copy())
    with pytest.raises(M.ProtocolError) as err:  # it follows delta 2, the mirror is at 0
        mirror.apply(frame)
    assert err.value.code == "gap"
    far = M.Frame(**{**frame.__dict__, "prev": 0, "seq": 1, "exact_ids": np.array([99], np.uint32)})
    with pytest.raises(M.ProtocolError) as err:
        mirror.apply(far)
    assert err.value.code == "bad_delta"
    twice = M.Frame(**{**frame.__dict__, "prev": 0, "seq": 1, "ids": np.array([1], np.uint32),
                       "exact_ids": np.array([1], np.uint32)})
    with pytest.raises(M.ProtocolError):
        mirror.apply(twice)
    other_version = M.Frame(**{**frame.__dict__, "prev": 0, "seq": 1, "version": 5,
                               "exact_ids": np.zeros(0, np.uint32), "exact_pos": np.zeros((0, 3), np.float32)})
    with pytest.raises(M.ProtocolError) as err:
        mirror.apply(other_version)
    assert err.value.code == "bad_delta"
    assert mirror.digest == before[0] and np.array_equal(mirror.positions, before[1])


def test_digest_reference_in_plain_python():
    """The digest spelled out with Python integers, straight from PROTOCOL.md."""
    mask = (1 << 64) - 1

    def mix(z):
        z ^= z >> 30
        z = (z * 0xBF58476D1CE4E5B9) & mask
        z ^= z >> 27
        z = (z * 0x94D049BB133111EB) & mask
        return z ^ (z >> 31)

    def chain(key, words):
        h = mix(key ^ words[0])
        for w in words[1:]:
            h = mix(h ^ w)
        return h

    rng = np.random.default_rng(5)
    pos = rng.normal(size=(20, 3)).astype(np.float32)
    faces = rng.integers(0, 20, size=(15, 3)).astype(np.uint32)
    slots = rng.choice(100, 15, replace=False).astype(np.uint32)
    bits = pos.view("<u4")
    expect = 0
    for i in range(20):
        expect = (expect + chain(0x9E3779B97F4A7C15, [i, *map(int, bits[i])])) & mask
    for s, f in zip(slots, faces):
        expect = (expect + chain(0xD1B54A32D192ED03, [int(s), *map(int, f)])) & mask
    assert dg.full_digest(pos, slots, faces) == expect


@pytest.mark.parametrize("nv,nf", [(0, 0), (1, 0), (0, 1), (7, 12), (300, 500)])
def test_signed_total_is_the_signed_sum_of_the_terms(nv, nf):
    """The per-delta update (all rows chained in place) against the terms one by one, with random signs."""
    rng = np.random.default_rng(nv + nf)
    vs = rng.integers(0, 1 << 31, nv)
    pos = rng.normal(size=(nv, 3)).astype(np.float32)
    fs = rng.integers(0, 1 << 31, nf)
    fv = rng.integers(0, 1 << 31, (nf, 3)).astype(np.uint32)
    negative = rng.random(nv + nf) < 0.4
    terms = [int(t) for t in dg.vertex_terms(vs, pos)] + [int(t) for t in dg.face_terms(fs, fv)]
    expect = sum(-t if neg else t for t, neg in zip(terms, negative)) % (1 << 64)
    assert dg.signed_total(vs, pos, fs, fv, negative) == expect


def test_server_digest_kernels_match_the_protocol_digest():
    from lacero_server.service.digest import face_total, vertex_total
    rng = np.random.default_rng(9)
    pos = rng.normal(size=(300, 3)).astype(np.float32)
    faces = rng.integers(0, 300, size=(500, 3)).astype(np.uint32)
    slots = np.arange(500, dtype=np.uint32) * 3
    assert dg.add(vertex_total(np.arange(300), pos), face_total(slots, faces)) == dg.full_digest(pos, slots, faces)
    # a change record's update in one pass: its vertices and faces in, the removed faces out
    from lacero_server.service.digest import change_total
    gone = np.arange(0, 500, 7, dtype=np.int32)
    gone_fv = rng.integers(0, 300, size=(len(gone), 3)).astype(np.int32)
    vs = np.arange(40, 90, dtype=np.int32)
    negative = np.r_[np.zeros(len(vs) + len(slots), bool), np.ones(len(gone), bool)]
    expect = dg.signed_total(vs, pos[vs], np.r_[slots, gone], np.r_[faces, gone_fv.astype(np.uint32)], negative)
    assert change_total(vs, pos[vs], slots.astype(np.int32), faces.astype(np.int32), gone, gone_fv) == expect


def test_encode_fields_gives_the_bytes_of_the_message():
    from dataclasses import fields as dc_fields
    for name in NAMES:
        msg = M.decode((VECTORS / f"{name}.msgpack").read_bytes())
        values = {f.name: getattr(msg, f.name) for f in dc_fields(msg)}
        assert type(msg).encode_fields(**values) == msg.encode(), name
    d = M.Delta.encode_fields(session="s", seq=2, prev=1, version=1, vertex_ids=np.zeros(0, np.int32),
                              vertex_pos=np.zeros((0, 3)), face_removed=[], face_ids=[], face_vert=np.zeros((0, 3)),
                              moved_ids=[], moved_pos=np.zeros((0, 3)), digest=5, client="c", pose_seq=3, pose_t=1)
    assert M.decode(d).server_us == 0 and len(M.decode(d).face_uv) == 0  # defaults filled in
    with pytest.raises(TypeError, match="vertex_ids"):
        M.Delta.encode_fields(session="s", seq=2, prev=1, version=1)
    with pytest.raises(TypeError, match="colour"):
        M.Ack.encode_fields(session="s", op="x", seq=1, version=1, colour="red")


def test_round_trips_of_every_vector():
    for name in NAMES:
        msg = M.decode((VECTORS / f"{name}.msgpack").read_bytes())
        assert M.decode(msg.encode()).encode() == msg.encode()


def _raw(**body):
    return msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize("data,code", [
    (b"\xc1\x00garbage", "bad_message"),
    (msgpack.packb([1, 2, 3]), "bad_message"),
    (_raw(v=2, kind="pose"), "bad_version"),
    (_raw(v=True, kind="pose"), "bad_version"),
    (_raw(v=1.0, kind="pose"), "bad_version"),  # v is the integer 1
    # a client id names the client's pose key: 1-64 characters of A-Z a-z 0-9 _ -
    (_raw(v=1, kind="join", client="a/b", mesh=None, width=0.0, blade_length=0.02), "bad_message"),
    (_raw(v=1, kind="join", client="", mesh=None, width=0.0, blade_length=0.02), "bad_message"),
    (_raw(v=1, kind="control", client="c" * 65, op="reset"), "bad_message"),
    (_raw(v=1, kind="snapshot_request", client="x.y"), "bad_message"),
    (_raw(v=1, kind="pose", client="x y", seq=1, t=0.0, tool="scalpel", p=[0, 0, 0], q=[0, 0, 0, 1],
          active=True), "bad_message"),
    (_raw(v=1, kind="teleport"), "unknown_kind"),
    (_raw(v=1, kind="pose", client="c", seq=1, t=0.0, tool="scalpel", p=[0, 0, float("nan")], q=[0, 0, 0, 1],
          active=True), "bad_message"),
    (_raw(v=1, kind="pose", client="c", seq=1, t=0.0, tool="scalpel", p=[0, 0, 0], q=[0, 0, 0, 0],
          active=True), "bad_pose"),
    (_raw(v=1, kind="pose", client="c", seq=-1, t=0.0, tool="scalpel", p=[0, 0, 0], q=[0, 0, 0, 1],
          active=True), "bad_message"),
    (_raw(v=1, kind="pose", client="c", seq=1, t=0.0, tool="scalpel", p=[0, 0], q=[0, 0, 0, 1], active=True),
     "bad_message"),
    (_raw(v=1, kind="pose", client="c", seq=1, t=0.0, tool="scalpel", p=[0, 0, 0], q=[0, 0, 0, 1]),
     "bad_message"),
    (_raw(v=1, kind="join", client="c", mesh=None, width=-1.0, blade_length=0.02), "bad_message"),
    # width and blade_length have no wire default (the Python class's defaults are for building messages)
    (_raw(v=1, kind="join", client="c", mesh=None, blade_length=0.02), "bad_message"),
    (_raw(v=1, kind="join", client="c", mesh=None, width=0.0), "bad_message"),
    (_raw(v=1, kind="error", code="internal", message="x"), "bad_message"),
    (_raw(v=1, kind="control", client="c", op="explode"), "bad_message"),
    (_raw(v=1, kind="control", client="c", op="set_transform", transform=None), "bad_message"),
    (_raw(v=1, kind="control", client="c", op="place_collider", name="ball", centre=[0, 0, 0]), "bad_message"),
    (_raw(v=1, kind="control", client="c", op="place_collider", name="ball", centre=[0, 0, 0], radius=-1.0),
     "bad_message"),
    (_raw(v=1, kind="control", client="c", op="remove_collider"), "bad_message"),
    (_raw(v=1, kind="control", client="c", op="set_physics", stiffness="stiff"), "bad_message"),
    (_raw(v=1, kind="pose", client="c", seq=1, t=0.0, tool="probe", p=[0, 0, 0], q=[0, 0, 0, 1], active=True,
          radius=-0.01), "bad_pose"),
    (_raw(v=1, kind="frame", session="s", seq=2, prev=1, version=0, t=0.0, origin=[0, 0, 0], step=[1, 1, 1],
          ids=np.zeros(2, np.uint32).tobytes(), mask=b"", q=np.zeros((1, 3), np.uint16).tobytes(), exact_ids=b"",
          exact_pos=b"", digest=0), "bad_message"),
    (_raw(v=1, kind="frame", session="s", seq=2, prev=1, version=0, t=0.0, origin=[0, 0, 0], step=[1, 1, 1],
          ids=np.ones(1, np.uint32).tobytes(), mask=b"\x01", q=np.zeros((1, 3), np.uint16).tobytes(),
          exact_ids=b"", exact_pos=b"", digest=0), "bad_message"),
    (_raw(v=1, kind="frame", session="s", seq=2, prev=1, version=0, t=0.0, origin=[0, 0, 0], step=[1, 1, 1],
          ids=b"", mask=b"\x03", q=np.zeros((1, 3), np.uint16).tobytes(), exact_ids=b"", exact_pos=b"",
          digest=0), "bad_message"),
])
def test_malformed_messages_raise_one_protocol_error(data, code):
    with pytest.raises(M.ProtocolError) as err:
        M.decode(data)
    assert err.value.code == code


def test_only_optional_and_may_omit_fields_may_be_left_out():
    """A missing key of an optional (``?``) type reads as nil, a MAY_OMIT field as its default; any other missing
    field is refused, naming it."""
    join = M.decode(_raw(v=1, kind="join", client="c", width=0.0, blade_length=0.03))
    assert join.mesh is None and join.d is None and join.blade_length == 0.03
    pose = M.decode(_raw(v=1, kind="pose", client="c", seq=1, t=0.0, tool="probe", p=[0, 0, 0], q=[0, 0, 0, 1],
                         active=True))
    assert pose.radius == 0.0
    assert M.decode(_raw(v=1, kind="control", client="c", op="reset")).transform is None
    for name in NAMES:
        msg = M.decode((VECTORS / f"{name}.msgpack").read_bytes())
        body = msgpack.unpackb(msg.encode(), raw=False)
        types = dict(type(msg).FIELDS)
        for key in types:
            short = msgpack.packb({k: v for k, v in body.items() if k != key}, use_bin_type=True)
            if types[key].endswith("?") or key in type(msg).MAY_OMIT:
                try:
                    M.decode(short)
                except M.ProtocolError as exc:  # only an op's own rule may want it (place_collider's name)
                    assert "is missing" not in str(exc) and key in str(exc), (name, key, exc)
            else:
                with pytest.raises(M.ProtocolError, match=rf"{msg.KIND}\.{key} is missing"):
                    M.decode(short)


def test_binary_arrays_are_checked_for_dtype_and_shape():
    snap = M.decode((VECTORS / "snapshot.msgpack").read_bytes())
    body = msgpack.unpackb(snap.encode(), raw=False)
    bad = dict(body, positions=body["positions"][:-1])  # not a whole number of float32 x 3 rows
    with pytest.raises(M.ProtocolError, match="positions"):
        M.decode(msgpack.packb(bad, use_bin_type=True))
    nan = np.array([[math.nan, 0, 0]] * 4, np.float32).tobytes()
    with pytest.raises(M.ProtocolError, match="NaN"):
        M.decode(msgpack.packb(dict(body, positions=nan), use_bin_type=True))
    rows = dict(body, face_ids=np.zeros(3, np.uint32).tobytes())
    with pytest.raises(M.ProtocolError, match="face_vert"):
        M.decode(msgpack.packb(rows, use_bin_type=True))


def test_size_cap():
    with pytest.raises(M.ProtocolError) as err:
        M.decode(b"\x00" * 2000, max_bytes=1000)
    assert err.value.code == "too_large"


def test_unknown_fields_are_ignored():
    body = msgpack.unpackb((VECTORS / "pose.msgpack").read_bytes(), raw=False)
    body["haptics"] = [1, 2, 3]
    assert same(M.decode(msgpack.packb(body)), M.decode((VECTORS / "pose.msgpack").read_bytes()))


def test_mirror_refuses_a_delta_that_does_not_follow_and_changes_nothing():
    snap = M.decode((VECTORS / "snapshot.msgpack").read_bytes())
    delta = M.decode((VECTORS / "delta.msgpack").read_bytes())
    mirror = Mirror(snap)
    before = (mirror.digest, mirror.seq, mirror.positions.copy(), mirror.face_vert.copy(), mirror.face_alive.copy())
    skipped = M.decode((VECTORS / "delta_empty.msgpack").read_bytes())  # seq 2 after 1: a gap here
    with pytest.raises(M.ProtocolError) as err:
        mirror.apply(skipped)
    assert err.value.code == "gap"
    bad = M.Delta(**{**delta.__dict__, "face_removed": np.array([7], np.uint32)})
    with pytest.raises(M.ProtocolError):
        mirror.apply(bad)
    after = (mirror.digest, mirror.seq, mirror.positions, mirror.face_vert, mirror.face_alive)
    assert before[0] == after[0] and before[1] == after[1]
    for x, y in zip(before[2:], after[2:]):
        assert np.array_equal(x, y)


def test_protocol_package_needs_only_numpy_and_msgpack():
    code = ("import sys, lacero_protocol.messages, lacero_protocol.mirror, lacero_protocol.gesture, "
            "lacero_protocol.keys, lacero_protocol.zconf, lacero_protocol.change; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('numba', 'trimesh', 'zenoh', 'lacero_server')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("endpoint, needle", [
    ("tcp/127.0.0.1:notaport", "whole number"), ("tcp/127.0.0.1:99999", "whole number"),
    ("tcp/127.0.0.1:0", "whole number"), ("tcp/[::1", "host:port"), ("udp/127.0.0.1", "host:port"),
    ("foo", "<protocol>/<address>"), ("tcp/", "<protocol>/<address>"), ("", "<protocol>/<address>"),
])
def test_endpoints_are_checked_before_zenoh_takes_them(endpoint, needle):
    """Zenoh takes tcp/127.0.0.1:notaport and then never connects: the flags are checked first."""
    from lacero_protocol.zconf import check_endpoint

    with pytest.raises(ValueError, match=needle) as err:
        check_endpoint("-e", endpoint)
    assert repr(endpoint) in str(err.value) and "-e" in str(err.value)


def test_good_endpoints_pass():
    from lacero_protocol.zconf import check_endpoint

    for ep in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1", "udp/10.0.0.1:7447#iface=lo",
               "tcp/127.0.0.1:7447?prio=1", "unixsock-stream/tmp/sock", "serial//dev/ttyUSB0#baudrate=9600"):
        assert check_endpoint("-e", ep) == ep
    assert check_endpoint("-l", "tcp/127.0.0.1:0", listen=True)  # any free port, to listen on


def test_a_bad_endpoint_is_bad_input_for_the_simulated_headset(capsys):
    from lacero_sim.cli import main

    assert main(["replay", "straight", "-e", "tcp/127.0.0.1:notaport", "--join-timeout", "1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "tcp/127.0.0.1:notaport" in err[0] and "port" in err[0]
