"""Protocol v1 messages: frozen dataclasses with explicit msgpack encode/decode (see PROTOCOL.md).

Every message is a msgpack map with string keys. Two keys are common: ``"v"`` (protocol version, 1) and
``"kind"`` (the message type). Arrays travel as msgpack ``bin`` holding little-endian bytes of a fixed dtype
and a shape implied by the field (``f4x3``: float32 rows of 3; ``u4``: uint32; ``u4x3``: uint32 rows of 3).
:func:`decode` checks version, kind, every field's type, dtype and shape, and raises one
:class:`ProtocolError` for anything malformed. Fields are only ever appended; unknown keys are ignored.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields
from typing import ClassVar

import msgpack
import numpy as np

from .keys import is_id

VERSION = 1
DEFAULT_MAX_BYTES = 1 << 20


class ProtocolError(ValueError):
    """A message is malformed. ``code`` is the error code an error reply carries."""

    def __init__(self, message: str, code: str = "bad_message"):
        super().__init__(message)
        self.code = code


# -- field types ----------------------------------------------------------------------------------------------

_ARRAY = {"f4x3": ("<f4", 3), "f4x6": ("<f4", 6), "f4x9": ("<f4", 9), "u4": ("<u4", 0), "u4x3": ("<u4", 3),
          "u2x3": ("<u2", 3)}


def _none(cols: int):
    return lambda: np.zeros((0, cols), np.float32)


def _array_checker(dtype: str, cols: int):
    item = np.dtype(dtype).itemsize * max(cols, 1)
    floats = dtype == "<f4"
    shape = f"{dtype}{' x' + str(cols) if cols else ''}"

    empty = np.zeros((0, cols) if cols else 0, dtype)
    empty.flags.writeable = False  # like the views of the message bytes

    def check(kind, name, value):
        if not isinstance(value, (bytes, bytearray)):
            raise ProtocolError(f"{kind}.{name} must be binary ({shape})")
        if not value:
            return empty
        if len(value) % item:
            raise ProtocolError(f"{kind}.{name} has {len(value)} bytes, not a whole number of {item}-byte rows")
        arr = np.frombuffer(value, dtype=dtype)
        if cols:
            arr = arr.reshape(-1, cols)
        if floats and len(arr) and not np.isfinite(arr).all():
            raise ProtocolError(f"{kind}.{name} holds NaN or infinity")
        return arr
    return check


def _check_bin(kind, name, value):
    if not isinstance(value, (bytes, bytearray)):
        raise ProtocolError(f"{kind}.{name} must be binary")
    return bytes(value)


def _exact(pytype, what: str):
    def check(kind, name, value):
        if type(value) is not pytype:
            raise ProtocolError(f"{kind}.{name} must be {what}")
        return value
    return check


_check_str = _exact(str, "a string")
_check_bool = _exact(bool, "true or false")


def _check_int(kind, name, value):
    if type(value) is not int or value < 0 or value >= 1 << 64:
        raise ProtocolError(f"{kind}.{name} must be a non-negative integer")
    return value


def _check_float(kind, name, value):
    if type(value) is float:
        if value - value != 0.0:  # NaN or infinity
            raise ProtocolError(f"{kind}.{name} must be a finite number")
        return value
    if type(value) is not int:
        raise ProtocolError(f"{kind}.{name} must be a finite number")
    return float(value)


def _check_str_or_nil(kind, name, value):
    if value is not None and type(value) is not str:
        raise ProtocolError(f"{kind}.{name} must be a string or nil")
    return value


def _vec_checker(n: int):
    def check(kind, name, value):
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise ProtocolError(f"{kind}.{name} must be an array of {n} numbers")
        out = []
        for x in value:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ProtocolError(f"{kind}.{name} must hold {n} finite numbers")
            out.append(float(x))
        return tuple(out)
    return check


def _or_nil(check):
    return lambda kind, name, value: None if value is None else check(kind, name, value)


def _checker(ftype: str):
    """The validating reader of one field type: ``check(kind, name, value)`` returns the field's value (arrays
    as read-only views of the message bytes) or raises ProtocolError naming the field."""
    if ftype in _ARRAY:
        return _array_checker(*_ARRAY[ftype])
    plain = {"bin": _check_bin, "str": _check_str, "int": _check_int, "uint64": _check_int, "float": _check_float,
             "bool": _check_bool, "str?": _check_str_or_nil}
    if ftype in plain:
        return plain[ftype]
    if ftype.endswith("?"):
        return _or_nil(_checker(ftype[:-1]))
    if ftype.startswith("vec"):
        return _vec_checker(int(ftype[3:]))
    raise AssertionError(ftype)


def _encoder(ftype: str):
    """How one field type goes on the wire: arrays as little-endian bytes, numbers as msgpack float 64."""
    if ftype in _ARRAY:
        dtype = _ARRAY[ftype][0]
        return lambda value: np.ascontiguousarray(value, dtype=dtype).tobytes() if len(value) else b""
    if ftype.startswith("vec"):
        return lambda value: None if value is None else [float(x) for x in value]
    if ftype in ("float", "float?"):
        return lambda value: None if value is None else float(value)
    return None  # as it is


@dataclass(frozen=True)
class Message:
    KIND: ClassVar[str] = ""
    FIELDS: ClassVar[tuple[tuple[str, str], ...]] = ()
    #: fields a sender may leave out besides the optional (``?``) ones: a decoder takes their default. Every other
    #: field must be there, whatever default the class gives it for building messages in Python
    MAY_OMIT: ClassVar[frozenset[str]] = frozenset()

    def encode(self) -> bytes:
        body = {"v": VERSION, "kind": self.KIND}
        for name, enc in _codecs(type(self))[1]:
            value = getattr(self, name)
            body[name] = value if enc is None else enc(value)
        return msgpack.packb(body, use_bin_type=True)

    @classmethod
    def encode_fields(cls, **values) -> bytes:
        """The bytes of ``cls(**values).encode()`` without making the message, for a sender on a hot path.
        Fields left out take their defaults; a missing required field is a TypeError, as for the class."""
        defaults = _defaults(cls)
        if not values.keys() <= defaults.keys():
            raise TypeError(f"{cls.__name__} has no field {', '.join(sorted(values.keys() - defaults.keys()))}")
        body = {"v": VERSION, "kind": cls.KIND}
        for name, enc in _codecs(cls)[1]:
            if name in values:
                value = values[name]
            elif defaults[name] is not None:
                value = defaults[name]()
            else:
                raise TypeError(f"{cls.__name__}: the field {name!r} is required")
            body[name] = value if enc is None else enc(value)
        return msgpack.packb(body, use_bin_type=True)


_CODECS: dict[type, tuple] = {}
_DEFAULTS: dict[type, dict] = {}
_WIRE_DEFAULTS: dict[type, dict] = {}


def _defaults(cls) -> dict:
    """Per message class, built once: field name -> a function giving its default, or None for a required field
    (one a message may not omit)."""
    d = _DEFAULTS.get(cls)
    if d is None:
        d = {}
        for f in fields(cls):
            if f.default_factory is not MISSING:
                d[f.name] = f.default_factory
            elif f.default is not MISSING:
                d[f.name] = (lambda v: lambda: v)(f.default)
            else:
                d[f.name] = None
        _DEFAULTS[cls] = d
    return d


def _wire_defaults(cls) -> dict:
    """Per message class, built once: field name -> a function giving the value a decoder takes when the field is
    missing, or None when a message must carry it (PROTOCOL.md: optional types and ``MAY_OMIT`` fields only)."""
    d = _WIRE_DEFAULTS.get(cls)
    if d is None:
        kinds = dict(cls.FIELDS)
        d = _WIRE_DEFAULTS[cls] = {name: make if kinds[name].endswith("?") or name in cls.MAY_OMIT else None
                                   for name, make in _defaults(cls).items()}
    return d


def _codecs(cls) -> tuple:
    """Per message class, built once: ((name, checker) per field, (name, encoder) per field)."""
    c = _CODECS.get(cls)
    if c is None:
        c = _CODECS[cls] = (tuple((n, _checker(t)) for n, t in cls.FIELDS),
                            tuple((n, _encoder(t)) for n, t in cls.FIELDS))
    return c


_KINDS: dict[str, type[Message]] = {}


def _register(cls):
    _KINDS[cls.KIND] = cls
    return cls


@_register
@dataclass(frozen=True)
class Join(Message):
    """Create or join a session (query payload). ``mesh`` None means the built-in default tissue."""

    KIND: ClassVar[str] = "join"
    FIELDS: ClassVar = (("client", "str"), ("mesh", "str?"), ("width", "float"), ("blade_length", "float"),
                        ("d", "float?"))
    client: str
    mesh: str | None = None
    width: float = 0.0
    blade_length: float = 0.02
    d: float | None = None  # particle range of a new session (None: the server's default for the tissue)


@_register
@dataclass(frozen=True)
class Joined(Message):
    """Reply to a join: the session as it is now."""

    KIND: ClassVar[str] = "joined"
    FIELDS: ClassVar = (("session", "str"), ("client", "str"), ("seq", "int"), ("version", "int"),
                        ("width", "float"), ("vertex_count", "int"), ("face_count", "int"),
                        ("transform", "vec16"))
    session: str
    client: str
    seq: int
    version: int
    width: float
    vertex_count: int
    face_count: int
    transform: tuple


@_register
@dataclass(frozen=True)
class SnapshotRequest(Message):
    KIND: ClassVar[str] = "snapshot_request"
    FIELDS: ClassVar = (("client", "str"),)
    client: str


@_register
@dataclass(frozen=True)
class Snapshot(Message):
    """All a client needs to draw, current at delta ``seq``."""

    KIND: ClassVar[str] = "snapshot"
    FIELDS: ClassVar = (("session", "str"), ("seq", "int"), ("version", "int"), ("positions", "f4x3"),
                        ("face_ids", "u4"), ("face_vert", "u4x3"), ("digest", "uint64"), ("transform", "vec16"),
                        ("face_uv", "f4x6"), ("face_normal", "f4x9"))
    MAY_OMIT: ClassVar = frozenset({"face_uv", "face_normal"})
    session: str
    seq: int
    version: int
    positions: np.ndarray
    face_ids: np.ndarray
    face_vert: np.ndarray
    digest: int
    transform: tuple
    face_uv: np.ndarray = field(default_factory=_none(6))  # per live face: u, v of its 3 corners, or no rows
    face_normal: np.ndarray = field(default_factory=_none(9))  # per live face: its 3 corners' normals


@_register
@dataclass(frozen=True)
class Pose(Message):
    """One tool pose sample, in the session's world frame (metres; q = x, y, z, w)."""

    KIND: ClassVar[str] = "pose"
    TOOLS: ClassVar = ("scalpel", "grabber", "probe")
    FIELDS: ClassVar = (("client", "str"), ("seq", "int"), ("t", "float"), ("tool", "str"), ("p", "vec3"),
                        ("q", "vec4"), ("active", "bool"), ("radius", "float"))
    MAY_OMIT: ClassVar = frozenset({"radius"})
    client: str
    seq: int
    t: float
    tool: str
    p: tuple
    q: tuple
    active: bool
    radius: float = 0.0  # probe: sphere radius; grabber: reach (metres; 0: the session's default)


@_register
@dataclass(frozen=True)
class Delta(Message):
    """What one pose changed. ``seq`` follows ``prev`` by one; the record fields are a change record (see
    PROTOCOL.md) with positions as float32; ``digest`` is the state's digest after applying it."""

    KIND: ClassVar[str] = "delta"
    FIELDS: ClassVar = (("session", "str"), ("seq", "int"), ("prev", "int"), ("version", "int"),
                        ("vertex_ids", "u4"), ("vertex_pos", "f4x3"), ("face_removed", "u4"),
                        ("face_ids", "u4"), ("face_vert", "u4x3"), ("moved_ids", "u4"), ("moved_pos", "f4x3"),
                        ("digest", "uint64"), ("client", "str"), ("pose_seq", "int"), ("pose_t", "float"),
                        ("server_us", "int"), ("face_uv", "f4x6"), ("face_normal", "f4x9"))
    MAY_OMIT: ClassVar = frozenset({"server_us", "face_uv", "face_normal"})
    session: str
    seq: int
    prev: int
    version: int
    vertex_ids: np.ndarray
    vertex_pos: np.ndarray
    face_removed: np.ndarray
    face_ids: np.ndarray
    face_vert: np.ndarray
    moved_ids: np.ndarray
    moved_pos: np.ndarray
    digest: int
    client: str
    pose_seq: int
    pose_t: float
    server_us: int = 0
    face_uv: np.ndarray = field(default_factory=_none(6))  # per written face, when the tissue has UVs
    face_normal: np.ndarray = field(default_factory=_none(9))  # per written face, when it has normals


@_register
@dataclass(frozen=True)
class Control(Message):
    """A session operation (query payload); see PROTOCOL.md for each op and the fields it reads."""

    KIND: ClassVar[str] = "control"
    OPS: ClassVar = ("leave", "reset", "close", "set_transform", "set_physics", "get_physics", "place_collider",
                     "remove_collider", "particles", "play", "pause", "seek", "get_animation")
    PHYSICS: ClassVar = ("stiffness", "damping", "coupling", "d", "rate")
    FIELDS: ClassVar = (("client", "str"), ("op", "str"), ("transform", "vec16?"), ("stiffness", "float?"),
                        ("damping", "float?"), ("coupling", "float?"), ("d", "float?"), ("rate", "float?"),
                        ("name", "str?"), ("centre", "vec3?"), ("radius", "float?"), ("clip", "str?"),
                        ("time", "float?"), ("loop", "bool?"))
    client: str
    op: str
    transform: tuple | None = None
    stiffness: float | None = None
    damping: float | None = None
    coupling: float | None = None
    d: float | None = None
    rate: float | None = None
    name: str | None = None  # a collider's name
    centre: tuple | None = None  # a collider's centre, world frame
    radius: float | None = None  # a collider's radius
    clip: str | None = None  # play: the clip to play, by name (None: the current one)
    time: float | None = None  # seek: seconds into the clip
    loop: bool | None = None  # play: loop the clip (None: as before)


@_register
@dataclass(frozen=True)
class Frame(Message):
    """Vertex positions the soft body moved, on the session's update stream (after the delta ``prev``).

    The quantised slots are ``ids``, or, when that is smaller, the set bits of ``mask`` (slot i is bit i % 8
    of byte i // 8), ascending. Their positions are quantised to 16 bits per axis in the session's box: the
    k-th slot is drawn at ``float32(origin + q[k] * step)`` per axis, computed in float64 (``step`` values are
    float32 numbers, so the product is exact). Vertices outside the box come as float32 in
    ``exact_ids``/``exact_pos``."""

    KIND: ClassVar[str] = "frame"
    FIELDS: ClassVar = (("session", "str"), ("seq", "int"), ("prev", "int"), ("version", "int"), ("t", "float"),
                        ("origin", "vec3"), ("step", "vec3"), ("ids", "u4"), ("mask", "bin"), ("q", "u2x3"),
                        ("exact_ids", "u4"), ("exact_pos", "f4x3"), ("digest", "uint64"))
    session: str
    seq: int
    prev: int
    version: int
    t: float
    origin: tuple
    step: tuple
    ids: np.ndarray
    mask: bytes
    q: np.ndarray
    exact_ids: np.ndarray
    exact_pos: np.ndarray
    digest: int

    def slots(self) -> np.ndarray:
        """The quantised slots, in the order of ``q``: ``ids``, or the set bits of ``mask``."""
        if len(self.ids) or not self.mask:
            return self.ids
        bits = np.unpackbits(np.frombuffer(self.mask, np.uint8), bitorder="little")
        return np.flatnonzero(bits).astype(np.uint32)

    def positions(self) -> np.ndarray:
        """The float32 positions of ``ids``, dequantised exactly as PROTOCOL.md specifies."""
        return dequantise(self.q, self.origin, self.step)


def dequantise(q: np.ndarray, origin, step) -> np.ndarray:
    """float32(origin + q * step) per axis, in float64 arithmetic (exact product: step is a float32 number)."""
    return (np.asarray(origin, np.float64) + q.astype(np.float64) * np.asarray(step, np.float64)).astype(np.float32)


@_register
@dataclass(frozen=True)
class Physics(Message):
    """Reply to ``set_physics`` and ``get_physics``: the soft-body parameters in force."""

    KIND: ClassVar[str] = "physics"
    FIELDS: ClassVar = (("session", "str"), ("stiffness", "float"), ("damping", "float"), ("coupling", "float"),
                        ("d", "float"), ("rate", "float"), ("particles", "int"), ("colliders", "int"),
                        ("seq", "int"))
    session: str
    stiffness: float
    damping: float
    coupling: float
    d: float
    rate: float
    particles: int
    colliders: int
    seq: int


@_register
@dataclass(frozen=True)
class Animation(Message):
    """Reply to ``play``, ``pause``, ``seek`` and ``get_animation``: the clip player of a skinned session."""

    KIND: ClassVar[str] = "animation"
    FIELDS: ClassVar = (("session", "str"), ("clip", "str"), ("clips", "str"), ("time", "float"),
                        ("duration", "float"), ("playing", "bool"), ("loop", "bool"), ("seq", "int"))
    session: str
    clip: str  # the current clip's name
    clips: str  # every clip's name, in the file's order, separated by newlines
    time: float
    duration: float
    playing: bool
    loop: bool
    seq: int


@_register
@dataclass(frozen=True)
class Particles(Message):
    """Reply to ``particles``: every live particle's position, rest position and member count (mesh frame)."""

    KIND: ClassVar[str] = "particles"
    FIELDS: ClassVar = (("session", "str"), ("seq", "int"), ("positions", "f4x3"), ("rest", "f4x3"),
                        ("counts", "u4"))
    session: str
    seq: int
    positions: np.ndarray
    rest: np.ndarray
    counts: np.ndarray


@_register
@dataclass(frozen=True)
class Ack(Message):
    KIND: ClassVar[str] = "ack"
    FIELDS: ClassVar = (("session", "str"), ("op", "str"), ("seq", "int"), ("version", "int"))
    session: str
    op: str
    seq: int
    version: int


@_register
@dataclass(frozen=True)
class Error(Message):
    """An error reply (or a log line, for publications). ``ref`` names what it refers to."""

    KIND: ClassVar[str] = "error"
    FIELDS: ClassVar = (("code", "str"), ("message", "str"), ("ref", "str"))
    code: str
    message: str
    ref: str = ""


def decode(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES, expect: type[Message] | None = None) -> Message:
    """Decode and validate one message. Raises ProtocolError naming what is wrong."""
    if len(data) > max_bytes:
        raise ProtocolError(f"message of {len(data)} bytes is over the {max_bytes}-byte cap", "too_large")
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for garbage
        raise ProtocolError(f"not valid msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise ProtocolError("a message must be a msgpack map")
    if type(body.get("v")) is not int or body["v"] != VERSION:  # the integer 1: not 1.0, not true
        raise ProtocolError(f"unsupported protocol version {body.get('v')!r} (this side speaks {VERSION})",
                            "bad_version")
    kind = body.get("kind")
    cls = _KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message kind {kind!r}", "unknown_kind")
    if expect is not None and cls is not expect:
        raise ProtocolError(f"expected a {expect.KIND!r} message, got {kind!r}", "unexpected_kind")
    # the message is filled in directly rather than through the frozen dataclass's __init__ (a setattr per
    # field): the fields are checked above and the messages have no __post_init__
    msg = object.__new__(cls)
    values = msg.__dict__
    defaults = _wire_defaults(cls)
    for name, check in _codecs(cls)[0]:
        if name in body:
            values[name] = check(kind, name, body[name])
        elif defaults[name] is not None:
            values[name] = defaults[name]()
        else:
            raise ProtocolError(f"{kind}.{name} is missing")
    validate = _VALIDATORS.get(cls)
    if validate is not None:
        validate(msg)
    return msg


def _validate_client(msg) -> None:
    """A client's id names its pose key: 1-64 characters of A-Z a-z 0-9 _ - (see PROTOCOL.md)."""
    if not is_id(msg.client):
        raise ProtocolError(f"{msg.KIND}.client must be 1-64 characters of A-Z a-z 0-9 _ -, got "
                            f"{msg.client[:70]!r}{'...' if len(msg.client) > 70 else ''}")


def _validate_pose(msg: Pose) -> None:
    _validate_client(msg)
    if max(abs(c) for c in msg.q) == 0.0:
        raise ProtocolError("pose.q is a zero quaternion", "bad_pose")
    if msg.radius < 0:
        raise ProtocolError("pose.radius must be >= 0", "bad_pose")


def _validate_join(msg: Join) -> None:
    _validate_client(msg)
    if msg.width < 0:
        raise ProtocolError("join.width must be >= 0")
    if not msg.blade_length > 0:
        raise ProtocolError("join.blade_length must be > 0")


def _validate_control(msg: Control) -> None:
    _validate_client(msg)
    if msg.op not in Control.OPS:
        raise ProtocolError(f"control.op must be one of {', '.join(Control.OPS)}, got {msg.op!r}")
    if msg.op == "set_transform" and msg.transform is None:
        raise ProtocolError("control.transform is required for set_transform")
    if msg.op == "place_collider" and (msg.centre is None or msg.radius is None):
        raise ProtocolError("control.centre and control.radius are required for place_collider")
    if msg.op in ("place_collider", "remove_collider") and msg.name is None:
        raise ProtocolError(f"control.name is required for {msg.op}")
    if msg.radius is not None and not msg.radius > 0:
        raise ProtocolError("control.radius must be > 0")
    if msg.op == "seek" and msg.time is None:
        raise ProtocolError("control.time is required for seek")


def _validate_frame(msg: Frame) -> None:
    if len(msg.ids) and msg.mask:
        raise ProtocolError("frame has both ids and a mask (one of them must be empty)")
    if len(msg.q) != len(msg.slots()) or len(msg.exact_pos) != len(msg.exact_ids):
        raise ProtocolError("frame position rows do not match its ids")
    if msg.seq != msg.prev + 1:
        raise ProtocolError("frame.seq must be frame.prev + 1")


def _validate_faces(msg: Snapshot | Delta) -> None:
    n = len(msg.face_ids)
    if len(msg.face_vert) != n:
        raise ProtocolError(f"{msg.KIND}.face_vert has {len(msg.face_vert)} rows for {n} face ids")
    for name in ("face_uv", "face_normal"):
        rows = len(getattr(msg, name))
        if rows not in (0, n):
            raise ProtocolError(f"{msg.KIND}.{name} has {rows} rows for {n} face ids (0 or one per face)")


def _validate_delta(msg: Delta) -> None:
    _validate_faces(msg)
    if len(msg.vertex_ids) != len(msg.vertex_pos):
        raise ProtocolError("delta.vertex_pos rows do not match delta.vertex_ids")
    if len(msg.moved_ids) != len(msg.moved_pos):
        raise ProtocolError("delta.moved_pos rows do not match delta.moved_ids")
    if msg.seq != msg.prev + 1:
        raise ProtocolError("delta.seq must be delta.prev + 1")


#: the checks across fields, per message class (field types are checked while decoding)
_VALIDATORS = {Pose: _validate_pose, Join: _validate_join, Control: _validate_control, Frame: _validate_frame,
               Snapshot: _validate_faces, Delta: _validate_delta, SnapshotRequest: _validate_client}


IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
