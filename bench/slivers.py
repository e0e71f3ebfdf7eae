#!/usr/bin/env python
"""Faces under 1 degree that tear steps write, over random strokes: the tear contract allows none beyond the
input's, and this counts how far the engine is from it.

The strokes are those of the tests (``tests/test_tear.py``: six straight strokes in 2 mm steps between random
points of the mesh's box, each with a random blade direction): on the shared bunny and spot, widths 0 and 2 mm,
seeds 0 .. --seeds - 1 (skipped when ``<repo>/../shared/models`` is absent), and on the generated sphere
(2 mm), creased box (both widths) and thin plate (width 0), seeds 100 .. 100 + --generated-seeds - 1.

Counts after a whole run move by a few either way with any change to the engine, since one changed step
changes every later one. So the main figure here is per step: the faces under 1 degree among the faces each
step's record writes (a later step often cuts such a face again). The contract itself is about the output, so
each case also gives the faces under 1 degree left at the end of its runs beyond the input's
(``left_in_output``), and how many runs left any (``runs_left_with_any``). A step whose plan would add such a
face is planned again with finer snaps (``engine.FINER_SNAPS``), and so is one whose plan leaves part of a chord
uncut: ``planned_again`` counts those steps, ``planned_again_still_adding`` those where no finer plan adds no
such face, ``defects`` the chord walks that gave up in the plans kept, and ``faces_afloat`` the faces left
with no neighbour beyond the input's.

With ``--base REV``, each step is also torn by REV's engine (a copy of ``lacero_server`` from git, renamed
``lacero_base``, with its own numba cache under ``~/.cache/lacero/bench_slivers/``) from the same state, a deep
copy of the working tree's engine just before the step; the two counts are then compared step by step. The
first run for a REV compiles its kernels (3-5 minutes on two cores).

The JSON lists, under ``steps``, each step that wrote such a face or (with ``--base``) differs from REV's: its
case, seed, ``sample`` (the index of its blade sample among the run's, from 0; each stroke's first sample tears
nothing) and both counts. With ``--base``, the steps where this engine writes more are printed too.

Writes bench/results/slivers.json; the last line of stdout is the same JSON object.
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import tarfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from meshcheck import isolated_face_count, sliver_count  # noqa: E402
from test_tear import RANDOM_MESHES, random_blades  # noqa: E402

from lacero_server.mesh.tissue import TissueMesh  # noqa: E402
from lacero_server.tear.engine import BladeSample, TearEngine  # noqa: E402
from lacero_server.tear.warmup import freeze_loaded, warm_up  # noqa: E402

SHARED = REPO.parent / "shared" / "models"
GENERATED = [("sphere", 0.002), ("creased", 0.002), ("creased", 0.0), ("thin plate", 0.0)]


def base_package(rev: str):
    """REV's lacero_server as the package ``lacero_base`` (extracted once per commit); its engine module."""
    sha = subprocess.check_output(["git", "-C", str(REPO), "rev-parse", "--verify", rev + "^{commit}"],
                                  text=True).strip()
    root = Path.home() / ".cache" / "lacero" / "bench_slivers" / sha
    pkg = root / "lacero_base"
    if not (pkg / "__init__.py").exists():
        data = subprocess.check_output(["git", "-C", str(REPO), "archive", sha, "server/src/lacero_server"])
        prefix = "server/src/lacero_server/"
        with tarfile.open(fileobj=BytesIO(data)) as tar:
            for m in tar.getmembers():
                if not m.isfile() or not m.name.startswith(prefix):
                    continue
                out = pkg / m.name[len(prefix):]
                out.parent.mkdir(parents=True, exist_ok=True)
                text = tar.extractfile(m).read()
                if out.suffix == ".py":
                    text = text.replace(b"lacero_server", b"lacero_base")
                out.write_bytes(text)
    sys.path.insert(0, str(root))
    return sha, importlib.import_module("lacero_base.tear.engine")


def transplant(obj, memo: dict):
    """A deep copy of ``obj`` with every lacero_server object made an instance of lacero_base's class of the
    same name (numpy arrays copied; protocol objects, shared by both, kept)."""
    key = id(obj)
    if key in memo:
        return memo[key]
    if obj is None or isinstance(obj, (int, float, bool, str, np.generic)):
        return obj
    if isinstance(obj, np.ndarray):
        out = obj.copy()
    elif isinstance(obj, list):
        out = [transplant(x, memo) for x in obj]
    elif isinstance(obj, tuple):
        out = tuple(transplant(x, memo) for x in obj)
    elif isinstance(obj, dict):
        out = {transplant(k, memo): transplant(v, memo) for k, v in obj.items()}
    elif type(obj).__module__.startswith("lacero_server"):
        cls = getattr(importlib.import_module(type(obj).__module__.replace("lacero_server", "lacero_base", 1)),
                      type(obj).__qualname__)
        out = object.__new__(cls)
        memo[key] = out
        for name, value in obj.__dict__.items():
            out.__dict__[name] = transplant(value, memo)
        return out
    else:
        return obj
    memo[key] = out
    return out


def written_slivers(mesh, record) -> int:
    return sliver_count(mesh.vertex_pos, record.face_vert) if len(record.face_ids) else 0


#: the wall time of each step (ms): of the steps planned again with finer snaps, and of the others
STEP_MS = {"planned_again": [], "others": []}


def run(pos, faces, rng, width, base_engine=None) -> dict:
    """Six random strokes; the faces under 1 degree each step wrote (and REV's engine, from the same states)."""
    engine = TearEngine(TissueMesh(pos, faces), width=width)
    here = base = steps = differ = worse = 0
    listed = []  # [sample index, faces written, by base]: the steps that wrote any, or differ from the base
    for stroke in random_blades(pos, rng):
        for tip, end in stroke:
            nb = None
            if base_engine is not None:
                other = transplant(engine, {})
                nb = written_slivers(other.mesh, other.step(base_engine.BladeSample(tip, end, True)).record)
            again = engine.replanned
            t0 = time.perf_counter()
            record = engine.step(BladeSample(tip, end, True)).record
            STEP_MS["planned_again" if engine.replanned > again else "others"].append((time.perf_counter() - t0) * 1e3)
            n = written_slivers(engine.mesh, record)
            if n or (nb is not None and nb != n):
                listed.append([steps, n, nb])
            here += n
            steps += 1
            if base_engine is not None:
                base += nb
                differ += nb != n
                worse += n > nb
        engine.end_stroke()
    m = engine.mesh
    live = m.face_vert[m.alive_faces()]
    extra = sliver_count(m.vertex_pos, live) - sliver_count(pos, faces)
    out = {"steps": steps, "slivers_written": here, "left_in_output": max(extra, 0),
           "runs_left_with_any": int(extra > 0), "planned_again": engine.replanned,
           "planned_again_still_adding": engine.slivers_left, "defects": engine.defects,
           "faces_afloat": max(isolated_face_count(live) - isolated_face_count(faces), 0)}
    if base_engine is not None:
        out.update(base_slivers_written=base, steps_differing=differ, steps_worse=worse)
    return out, listed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", help="a git revision to compare with, step by step from the same states")
    ap.add_argument("--seeds", type=int, default=10, help="seeds per shared model and width (default 10)")
    ap.add_argument("--generated-seeds", type=int, default=40, help="seeds per generated case (default 40)")
    args, _ = ap.parse_known_args()
    if args.seeds < 0 or args.generated_seeds < 0:
        ap.error("--seeds and --generated-seeds must be >= 0")
    t0 = time.perf_counter()
    mach = common.machine()
    warm_up()  # the kernels loaded (or compiled) before the first step is timed
    freeze_loaded()
    common.print_machine(mach)
    base_engine, sha = None, None
    if args.base:
        try:
            sha, base_engine = base_package(args.base)
        except subprocess.CalledProcessError:
            ap.error(f"--base {args.base!r}: not a revision of {REPO}")
    cases = []
    if SHARED.is_dir():
        import trimesh

        for name in ("bunny_3365.obj", "spot.obj"):
            tm = trimesh.load(SHARED / name, process=False)
            pos, faces = np.asarray(tm.vertices, float), np.asarray(tm.faces)
            for width in (0.0, 0.002):
                for seed in range(args.seeds):
                    cases.append((name, width, seed, pos, faces, np.random.default_rng(seed)))
    else:
        print(f"skipped: the shared models ({SHARED} does not exist)")
    for name, width in GENERATED:
        pos, faces = RANDOM_MESHES[name]()
        for seed in range(100, 100 + args.generated_seeds):
            rng = np.random.default_rng(seed)
            for other, mesh_fn in RANDOM_MESHES.items():  # as in the tests: the meshes before this one draw first
                if other == name:
                    break
                for _ in random_blades(mesh_fn()[0], rng):
                    pass
            cases.append((name, width, seed, pos, faces, rng))
    rows = {}
    listed = []
    for name, width, seed, pos, faces, rng in cases:
        r, at = run(pos, faces, rng, width, base_engine)
        key = f"{name} w={width:g}"
        row = rows.setdefault(key, {"runs": 0, "steps": 0, "slivers_written": 0})
        row["runs"] += 1
        for k, v in r.items():
            row[k] = row.get(k, 0) + v
        listed += [{"case": key, "seed": seed, "sample": i, "written": n, "by_base": nb} for i, n, nb in at]
    total = {k: sum(row.get(k, 0) for row in rows.values()) for k in next(iter(rows.values()))}
    step_ms = {name: common.summary(values) for name, values in STEP_MS.items()}
    res = {"bench": "slivers", "machine": mach, "base": sha, "cases": rows, "total": total, "step_ms": step_ms,
           "steps": listed, "bench_seconds": round(time.perf_counter() - t0, 1)}
    head = ["case", "runs", "steps", "faces < 1 deg written", "left in the output (runs)",
            "planned again (still adding)", "defects", "faces afloat"] + (
        ["by base", "steps differing", "steps worse"] if sha else [])
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for key, row in [*rows.items(), ("total", total)]:
        cells = [key, row["runs"], row["steps"], row["slivers_written"],
                 f"{row['left_in_output']} ({row['runs_left_with_any']})",
                 f"{row['planned_again']} ({row['planned_again_still_adding']})", row["defects"], row["faces_afloat"]]
        if sha:
            cells += [row["base_slivers_written"], row["steps_differing"], row["steps_worse"]]
        print("| " + " | ".join(str(c) for c in cells) + " |")
    a, o = step_ms["planned_again"], step_ms["others"]
    if a["n"] and o["n"]:
        print(f"step time, steps planned again (n = {a['n']}) against the others (n = {o['n']}): p50 "
              f"{a['p50_ms']:.3f} / {o['p50_ms']:.3f} ms ({a['p50_ms'] / o['p50_ms']:.1f}x), max {a['max_ms']:.3f} / "
              f"{o['max_ms']:.3f} ms" + (" (with --base, each step's time includes copying the engine)" if sha else ""))
    for e in listed:
        if e["by_base"] is not None and e["written"] > e["by_base"]:
            print(f"worse: {e['case']} seed {e['seed']} sample {e['sample']}: {e['written']} against {e['by_base']}")
    print(f"wrote {common.write_results('slivers', res)}")
    print(json.dumps(res, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
