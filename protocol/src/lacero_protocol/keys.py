"""Key expressions of protocol v1. ``<session>`` and ``<client>`` are chunks of [A-Za-z0-9_-], 1-64 long."""

from __future__ import annotations

import re

PREFIX = "lacero/v1"
_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")  # whole ids only (fullmatch: "$" would let a final newline by)


def is_id(value) -> bool:
    """Whether ``value`` may be a session or client id."""
    return isinstance(value, str) and _ID.fullmatch(value) is not None


def check_id(value: str, what: str) -> str:
    if not is_id(value):
        raise ValueError(f"{what} must be 1-64 characters of A-Z a-z 0-9 _ -, got {value!r}")
    return value


def session_root(session: str) -> str:
    return f"{PREFIX}/session/{check_id(session, 'session id')}"


def join(session: str) -> str:
    return f"{session_root(session)}/join"


def snapshot(session: str) -> str:
    return f"{session_root(session)}/snapshot"


def control(session: str) -> str:
    return f"{session_root(session)}/control"


def delta(session: str) -> str:
    return f"{session_root(session)}/delta"


def pose(session: str, client: str) -> str:
    return f"{session_root(session)}/pose/{check_id(client, 'client id')}"


def poses(session: str) -> str:
    """Every client's poses in a session (the server and other clients subscribe to this)."""
    return f"{session_root(session)}/pose/*"


# What the server declares: one queryable and one subscriber for all sessions. The queryable takes every key
# under session/ (** is zero or more chunks), so that a query on a key that is no query channel, deeper or
# shallower than one, gets an error back rather than nothing.
ALL_QUERIES = f"{PREFIX}/session/**"
ALL_POSES = f"{PREFIX}/session/*/pose/*"


def parse(key: str) -> tuple[str, str, str | None]:
    """(session, channel, client or None) of a key under lacero/v1/session; ValueError otherwise."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != "lacero" or parts[1] != "v1" or parts[2] != "session":
        raise ValueError(f"not a Lacero v1 session key: {key!r}")
    session, channel = parts[3], parts[4] if len(parts) > 4 else ""
    client = parts[5] if channel == "pose" and len(parts) == 6 else None
    return session, channel, client
