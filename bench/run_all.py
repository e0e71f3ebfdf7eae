#!/usr/bin/env python
"""Run every benchmark script in bench/ (each bench/*.py except this file and common.py), one subprocess each
with this interpreter, from the repository root. Exits non-zero if any of them fails (or none was found).

Usage: python bench/run_all.py [extra args passed to every script]
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
SKIP = {"run_all.py", "common.py"}


def main(argv: list[str]) -> int:
    scripts = sorted(p for p in BENCH.glob("*.py") if p.name not in SKIP and not p.name.startswith("_"))
    if not scripts:
        print(f"run_all: no benchmark scripts in {BENCH}", file=sys.stderr)
        return 1
    results = []
    for script in scripts:
        print(f"==> {script.relative_to(BENCH.parent)}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, str(script), *argv], cwd=str(BENCH.parent))
        results.append((script.name, rc, time.perf_counter() - t0))
        print(f"<== {script.name}: {'ok' if rc == 0 else f'FAILED (exit {rc})'} in {results[-1][2]:.1f} s",
              flush=True)
    print()
    print("run_all summary")
    for name, rc, dt in results:
        print(f"  {name:24s} {'ok' if rc == 0 else f'FAILED (exit {rc})':18s} {dt:7.1f} s")
    failed = [name for name, rc, _ in results if rc != 0]
    if failed:
        print(f"run_all: {len(failed)} of {len(results)} failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
