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


def config_entries(args) -> list[tuple[str, str]]:
    listen = args.listen if args.listen is not None else args._listen_default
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
