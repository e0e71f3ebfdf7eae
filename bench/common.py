"""Shared helpers for the benchmark scripts in bench/: machine description, percentiles, results, tables.

Not a benchmark itself (bench/run_all.py skips it). Import it from a script in bench/ with
``sys.path.insert(0, str(Path(__file__).resolve().parent))``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
RESULTS = BENCH / "results"
#: reference meshes live beside the checkout, never inside it
MODELS = REPO.parent / "shared" / "models"


def nearest_rank(values, pct: float) -> float:
    """Nearest-rank percentile; the project's own definition (lacero_server.offline.nearest_rank)."""
    from lacero_server.offline import nearest_rank as _nr

    return _nr(values, pct)


def summary(values) -> dict:
    """p50/p99/max (nearest rank) and the sample count of a list of milliseconds."""
    values = list(values)
    return {
        "n": len(values),
        "p50_ms": round(nearest_rank(values, 50), 4),
        "p99_ms": round(nearest_rank(values, 99), 4),
        "max_ms": round(max(values), 4) if values else 0.0,
    }


def dispatcher_signatures() -> int:
    """Total compiled signatures over every numba dispatcher in lacero_server's modules (a figure timed after
    warm-up must not have compiled anything)."""
    from numba.core.registry import CPUDispatcher

    total = 0
    for name, mod in list(sys.modules.items()):
        if not name.startswith("lacero_server") or mod is None:
            continue
        for obj in vars(mod).values():
            if isinstance(obj, CPUDispatcher):
                total += len(obj.signatures)
    return total


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    import numba
    import numpy

    u = platform.uname()
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    return {
        "processor": platform.processor(),
        "uname": f"{u.system} {u.release} {u.machine}",
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": affinity,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "numba": numba.__version__,
    }


def print_machine(m: dict) -> None:
    print("machine")
    for k, v in m.items():
        print(f"  {k:13s} {v}")


def write_results(name: str, data: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def verdict(value, target, smaller_is_better: bool = True) -> str:
    if value is None:
        return "n/a"
    ok = value <= target if smaller_is_better else value >= target
    return "PASS" if ok else "MISS"


def markdown_table(rows) -> str:
    """rows: [(figure, value str, target str, verdict str)]"""
    out = ["| figure | value | target | result |", "|---|---|---|---|"]
    for r in rows:
        out.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(out)


def flush() -> None:
    sys.stdout.flush()


def finish(name: str, res: dict, rows) -> int:
    """Print the table and notes, write bench/results/NAME.json, and print the JSON as the last line."""
    print()
    print(markdown_table(rows))
    print()
    if res.get("notes"):
        print("notes")
        for n in res["notes"]:
            print(f"  - {n}")
    path = write_results(name, res)
    print(f"wrote {path} ({res['bench_seconds']} s)")
    print(json.dumps(res, separators=(",", ":")))
    return 0
