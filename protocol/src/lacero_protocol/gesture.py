"""Recorded gestures: JSON Lines, one tool sample per line (specified in PROTOCOL.md, "Gesture files").

Line 1 is the header ``{"format": "lacero-gesture", "version": 1, "tool": {"kind": "scalpel",
"blade_length": L, "radius": R}}``. Every further line is a sample ``{"t": s, "p": [x, y, z], "q": [x, y, z,
w], "active": true}`` in mesh units (metres), right-handed, quaternion in x, y, z, w order. A sample may name
its tool (``"tool": "grabber"``) and its radius; unknown fields are ignored; a non-unit quaternion is
normalised. ``blade_length`` is required when any sample is a scalpel's; ``radius`` (the probe's sphere, the
grabber's reach) is optional.
"""

from __future__ import annotations

import json
import math
import stat
import sys
from dataclasses import dataclass, field
from pathlib import Path

FORMAT = "lacero-gesture"
VERSION = 1
TOOL_KINDS = ("scalpel", "grabber", "probe")


class GestureError(ValueError):
    """A gesture file is malformed; the message names the file, the line and what is wrong."""


@dataclass(frozen=True)
class ToolSpec:
    kind: str
    blade_length: float | None = None
    extra: dict = field(default_factory=dict)
    radius: float | None = None  # probe sphere radius / grabber reach, metres (None: the server's default)


@dataclass(frozen=True)
class GestureSample:
    t: float
    p: tuple[float, float, float]
    q: tuple[float, float, float, float]  # unit quaternion, x, y, z, w
    active: bool
    tool: str
    radius: float | None = None  # this sample's radius, when it gives one


def _positive(obj: dict, key: str, where: str, what: str) -> float | None:
    if key not in obj:
        return None
    value = _finite_number(obj[key], key, where)
    if value is None or value <= 0:
        raise GestureError(f"{where}: {what} must be a positive number of metres, got {json.dumps(obj[key])}")
    return value


@dataclass(frozen=True)
class Gesture:
    tool: ToolSpec
    samples: tuple[GestureSample, ...]


def _finite_number(v, what: str, where: str) -> float | None:
    """v as a finite float, or None if it is not a number (bools are not numbers)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        f = float(v)  # a JSON integer beyond float range overflows here
    except OverflowError:
        raise GestureError(f"{where}: {what} holds a number too large for a float") from None
    if not math.isfinite(f):
        raise GestureError(f"{where}: {what} holds NaN or infinity")
    return f


def _finite_vector(value, n: int, what: str, where: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise GestureError(f"{where}: {what} must be a list of {n} numbers, got {json.dumps(value)}")
    out = []
    for v in value:
        f = _finite_number(v, what, where)
        if f is None:
            raise GestureError(f"{where}: {what} must hold numbers, got {json.dumps(value)}")
        out.append(f)
    return tuple(out)


def _parse_json(text: str, where: str):
    def no_constant(c):  # NaN and Infinity are not JSON: rejected, not let through as floats
        raise GestureError(f"{where}: {c} is not a valid number")

    def finite_float(literal):  # nor is a number beyond float range, such as 1e400, anywhere on the line
        value = float(literal)
        if not math.isfinite(value):
            raise GestureError(f"{where}: {literal[:20]} is beyond a 64-bit float (it would be infinity)")
        return value

    try:
        return json.loads(text, parse_constant=no_constant, parse_float=finite_float)
    except GestureError:
        raise
    except json.JSONDecodeError as exc:
        raise GestureError(f"{where}: not valid JSON ({exc.msg} at column {exc.colno})") from None
    except ValueError:  # an integer of more digits than Python converts
        raise GestureError(f"{where}: a number has more than {sys.get_int_max_str_digits()} digits") from None
    except RecursionError:
        raise GestureError(f"{where}: not valid JSON (nested too deeply)") from None


def parse_header(obj, where: str) -> ToolSpec:
    if not isinstance(obj, dict):
        raise GestureError(f"{where}: the header must be a JSON object")
    if obj.get("format") != FORMAT:
        raise GestureError(f"{where}: header 'format' must be {FORMAT!r}, got {obj.get('format')!r}")
    version = obj.get("version")
    if type(version) is not int or version != VERSION:
        raise GestureError(f"{where}: unsupported gesture version {json.dumps(version)} (this reader knows 1)")
    tool = obj.get("tool")
    if not isinstance(tool, dict):
        raise GestureError(f"{where}: header 'tool' must be an object like {{\"kind\": \"scalpel\", ...}}")
    kind = tool.get("kind")
    if kind not in TOOL_KINDS:
        raise GestureError(f"{where}: tool kind must be one of {', '.join(TOOL_KINDS)}, got {kind!r}")
    blade = tool.get("blade_length")
    if kind == "scalpel":
        value = _finite_number(blade, "blade_length", where)
        if value is None or value <= 0:
            raise GestureError(f"{where}: scalpel blade_length must be a positive number of metres, "
                               f"got {json.dumps(blade)}")
        blade = value
    elif blade is not None:
        blade = _positive(tool, "blade_length", where, "blade_length")
    radius = _positive(tool, "radius", where, "tool radius")
    extra = {k: v for k, v in tool.items() if k not in ("kind", "blade_length", "radius")}
    return ToolSpec(kind=kind, blade_length=blade, extra=extra, radius=radius)


def parse_sample(obj, where: str, default_tool: str, previous_t: float | None) -> GestureSample:
    if not isinstance(obj, dict):
        raise GestureError(f"{where}: a sample must be a JSON object")
    for key in ("t", "p", "q"):
        if key not in obj:
            raise GestureError(f"{where}: sample is missing {key!r}")
    t = _finite_number(obj["t"], "'t'", where)
    if t is None:
        raise GestureError(f"{where}: 't' must be a finite number of seconds, got {json.dumps(obj['t'])}")
    if previous_t is not None and t < previous_t:
        raise GestureError(f"{where}: time goes backwards ({t} after {previous_t})")
    p = _finite_vector(obj["p"], 3, "'p'", where)
    q = _finite_vector(obj["q"], 4, "'q'", where)
    scale = max(abs(c) for c in q)
    if scale == 0.0:
        raise GestureError(f"{where}: 'q' is a zero quaternion")
    q = tuple(c / scale for c in q)  # scale first so the norm cannot overflow or underflow
    norm = math.sqrt(sum(c * c for c in q))
    q = tuple(c / norm for c in q)
    active = obj.get("active", True)
    if not isinstance(active, bool):
        raise GestureError(f"{where}: 'active' must be true or false, got {json.dumps(active)}")
    tool = obj.get("tool", default_tool)
    if tool not in TOOL_KINDS:
        raise GestureError(f"{where}: tool must be one of {', '.join(TOOL_KINDS)}, got {tool!r}")
    return GestureSample(t=float(t), p=p, q=q, active=active, tool=tool,
                         radius=_positive(obj, "radius", where, "'radius'"))


def loads(text: str, name: str = "<gesture>") -> Gesture:
    """Parse a gesture from its text. Raises GestureError naming ``name`` and the line."""
    header = None
    samples: list[GestureSample] = []
    last_t = None
    # a line ends at "\n", "\r\n" or a lone "\r" (JSON has neither raw in a string), and only there:
    # str.splitlines would also break at U+2028, U+0085, form feeds and the like, which JSON allows inside
    # strings, and number the lines after them wrongly
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{name}:{lineno}"
        obj = _parse_json(line, where)
        if header is None:
            header = parse_header(obj, where)
            continue
        s = parse_sample(obj, where, header.kind, last_t)
        if s.tool == "scalpel" and header.blade_length is None:
            raise GestureError(f"{where}: a scalpel sample needs the header's tool.blade_length")
        last_t = s.t
        samples.append(s)
    if header is None:
        raise GestureError(f"{name}:1: empty gesture file (expected a header line)")
    return Gesture(tool=header, samples=tuple(samples))


def load(path: str | Path) -> Gesture:
    """Read a gesture file (a regular file, or a pipe such as a shell's ``<(...)``; not a device)."""
    if str(path) == "":
        raise GestureError("the gesture file's path is empty")
    path = Path(path)
    try:
        mode = path.stat().st_mode
        if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) or stat.S_ISSOCK(mode):
            raise GestureError(f"{path}: cannot read gesture file (a device or socket, not a file)")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise GestureError(f"{path}: cannot read gesture file ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise GestureError(f"{path}: gesture file is not UTF-8 text") from None
    except MemoryError:
        raise GestureError(f"{path}: gesture file is too large to read") from None
    return loads(text, str(path))


def dumps(gesture: Gesture) -> str:
    tool = {"kind": gesture.tool.kind, **gesture.tool.extra}
    if gesture.tool.blade_length is not None:
        tool["blade_length"] = gesture.tool.blade_length
    if gesture.tool.radius is not None:
        tool["radius"] = gesture.tool.radius
    lines = [json.dumps({"format": FORMAT, "version": VERSION, "tool": tool})]
    for s in gesture.samples:
        obj = {"t": round(s.t, 6), "p": [round(c, 7) for c in s.p], "q": [round(c, 7) for c in s.q],
               "active": s.active}
        if s.tool != gesture.tool.kind:
            obj["tool"] = s.tool
        if s.radius is not None:
            obj["radius"] = s.radius
        lines.append(json.dumps(obj))
    return "\n".join(lines) + "\n"
