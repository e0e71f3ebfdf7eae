"""Command-line pieces shared by every Lacero program (standard library only).

Bad command-line input, like any bad input, gets one line that names the flag and exit code 2.
"""

from __future__ import annotations

import argparse
import math

EXIT_BAD_INPUT = 2


class OneLineParser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line and exit code 2."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def finite_number(name: str, minimum: float = 0.0, strict: bool = False):
    """An argparse type: a finite float >= minimum (> minimum when ``strict``), errors naming ``name``."""
    op = ">" if strict else ">="

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v) or v < minimum or (strict and v == minimum):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number {op} {minimum:g}, got {text!r}")
        return v
    return parse
