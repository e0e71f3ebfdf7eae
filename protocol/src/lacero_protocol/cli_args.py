"""Command-line pieces shared by every Lacero program (standard library only).

Bad command-line input, like any bad input, gets one line that names the flag and exit code 2.
"""

from __future__ import annotations

import argparse
import math
import re
import sys

EXIT_BAD_INPUT = 2

#: a negative number as a flag's value, in the forms argparse itself takes for an option (-1e-3, -inf)
_NEGATIVE = re.compile(r"-(?:\d[\d_]*\.?[\d_]*|\.\d[\d_]*)(?:[eE][-+]?\d[\d_]*)?|-(?:inf|infinity|nan)",
                       re.IGNORECASE)  # (float() takes digits grouped by _, as -1_000.5)


def attach_negative_values(args: list[str]) -> list[str]:
    """``--width -1e-3`` as ``--width=-1e-3``: argparse takes only plain negative numbers (``-0.001``) for values,
    and reads ``-1e-3`` as an unknown option (``expected one argument``), so the flag's own check never runs."""
    out: list[str] = []
    for tok in args:
        prev = out[-1] if out else ""
        if _NEGATIVE.fullmatch(tok) and prev.startswith("-") and prev != "--" and "=" not in prev \
                and not _NEGATIVE.fullmatch(prev):
            out[-1] = f"{prev}={tok}"
        else:
            out.append(tok)
    return out


class OneLineParser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line and exit code 2, and whose flags take negative values in any
    form a float has (so a bad one gets the flag's own message)."""

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        return super().parse_known_args(attach_negative_values(args), namespace)

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def finite_number(name: str, minimum: float = 0.0, strict: bool = False):
    """An argparse type: a finite float >= minimum (> minimum when ``strict``). Its errors follow argparse's
    "argument NAME:", which names the flag (``name`` is kept for callers that use the type outside argparse)."""
    op = ">" if strict else ">="

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(v) or v < minimum or (strict and v == minimum):
            raise argparse.ArgumentTypeError(f"must be a finite number {op} {minimum:g}, got {text!r}")
        return v
    return parse
