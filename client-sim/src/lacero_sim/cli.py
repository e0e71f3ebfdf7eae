"""Command-line entry point for ``lacero-sim`` (placeholder)."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lacero-sim",
        description="Simulated VR client for a Lacero server.",
    )
    parser.parse_args(argv)
    print(
        "lacero-sim: the networked client is not built yet (see issue 4)",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
