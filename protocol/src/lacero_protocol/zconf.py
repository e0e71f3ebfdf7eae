"""Zenoh session flags shared by the server and clients, as in the zenoh-python examples.

No zenoh import here (the protocol package stays numpy + msgpack): :func:`config_entries` returns the
(key, JSON5 value) pairs that each program inserts into its own ``zenoh.Config``.
"""

from __future__ import annotations

import argparse
import json
import re

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def add_zenoh_arguments(parser: argparse.ArgumentParser, listen_default: list[str] | None = None) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=("peer", "client", "router"), default="peer",
                   help="zenoh session mode (default peer)")
    g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("-l", "--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {listen_default or 'none'})")
    g.add_argument("-c", "--config", metavar="FILE", help="zenoh JSON5 configuration file")
    g.add_argument("--multicast-scouting", action="store_true",
                   help="enable multicast scouting (off by default: endpoints are explicit)")
    parser.set_defaults(_listen_default=listen_default or [])


#: endpoint protocols whose address is host:port
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(flag: str, endpoint: str, listen: bool = False) -> str:
    """An endpoint's host:port, checked for the protocols that take one (Zenoh itself would take a port that is
    no number, then never connect); ValueError naming the flag and the endpoint otherwise."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto or not rest:
        raise ValueError(f"{flag} {endpoint!r}: an endpoint is <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if proto not in _HOST_PORT:
        return endpoint
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, colon, port = address.rpartition(":")
    if host.startswith("["):
        ok_host = host.endswith("]") and len(host) > 2
    else:
        ok_host = bool(host) and "[" not in host and "]" not in host
    if not colon or not ok_host:
        raise ValueError(f"{flag} {endpoint!r}: a {proto} endpoint's address is host:port, e.g. {proto}/127.0.0.1:7447")
    if not port.isdigit() or not (0 if listen else 1) <= int(port) <= 65535:
        raise ValueError(f"{flag} {endpoint!r}: the port must be a whole number from {0 if listen else 1} to 65535")
    return endpoint


def config_entries(args) -> list[tuple[str, str]]:
    """The (key, JSON5 value) pairs of the flags; ValueError for an endpoint that is none."""
    listen = args.listen if args.listen is not None else args._listen_default
    for ep in args.connect:
        check_endpoint("-e", ep)
    for ep in listen:
        check_endpoint("-l", ep, listen=True)
    entries = [("mode", json.dumps(args.mode)),
               ("scouting/multicast/enabled", "true" if args.multicast_scouting else "false")]
    if args.connect:
        entries.append(("connect/endpoints", json.dumps(args.connect)))
    if listen:
        entries.append(("listen/endpoints", json.dumps(listen)))
    return entries


_RUST_PLACE = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error as one line for a person: the message inside Rust's debug text (``Json5Err(Message { msg:
    "..." })``), without the places in Zenoh's sources it names."""
    text = str(exc)
    inner = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    if inner:
        text = inner.group(1)
    text = _RUST_PLACE.sub("", text)
    return " ".join(text.split()).rstrip(".") or type(exc).__name__
