"""``lacero-server``: the Lacero server's command line.

Commands:
    tear MESH GESTURE --width W --out OUT --report REPORT.json [--open DIST]
        tear a mesh file offline along a recorded gesture (no network).
    demo [--out-dir DIR]
        tear the built-in default tissue along a built-in curved stroke and show what happened.

Bad input gets one line naming the file (and line) and what is wrong, and exit code 2; nothing partial is
written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other bad input
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _finite_nonneg(name):
    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v) or v < 0:
            raise argparse.ArgumentTypeError(f"{name} must be a finite number >= 0, got {text!r}")
        return v
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="lacero-server", description="Lacero: networked soft-body tearing for VR (server).")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug detail")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    t = sub.add_parser("tear", help="tear a mesh file offline along a recorded gesture")
    t.add_argument("mesh", type=Path, help="mesh file (obj, ply, stl, off, glb)")
    t.add_argument("gesture", type=Path, help="gesture in JSON Lines (see protocol/PROTOCOL.md)")
    t.add_argument("--width", type=_finite_nonneg("--width"), default=0.0,
                   help="gap width in mesh units (metres); 0 splits along the cut, > 0 removes the gap")
    t.add_argument("--open", type=_finite_nonneg("--open"), default=0.0, metavar="DIST",
                   help="push the lips of a width-0 tear apart by up to DIST each (default 0)")
    t.add_argument("--out", type=Path, required=True, help="torn mesh, written in the format of its suffix")
    t.add_argument("--report", type=Path, help="timing and size report (JSON)")

    d = sub.add_parser("demo", help="tear the built-in default tissue and report")
    d.add_argument("--out-dir", type=Path, default=Path("out"), help="where the torn mesh goes (default out/)")
    d.add_argument("--width", type=_finite_nonneg("--width"), default=0.002,
                   help="gap width of the demo tear in metres (default 0.002)")
    return p


def _check_out(path: Path, what: str) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{path}: the folder for {what} does not exist")
    if path.is_dir():
        raise ValueError(f"{path}: {what} names a folder, not a file")


def cmd_tear(args) -> int:
    from lacero_protocol.gesture import GestureError, load

    from .mesh.io import MeshError, load_mesh, save_mesh, write_atomic
    from .offline import tear_gesture
    from .tear.warmup import warm_up

    try:
        suffix = args.out.suffix.lower().lstrip(".")
        if suffix not in ("obj", "ply", "stl", "off", "glb", "gltf"):
            raise ValueError(f"{args.out}: unsupported output format {args.out.suffix!r} "
                             "(use .obj, .ply, .stl, .off or .glb)")
        _check_out(args.out, "--out")
        if args.report is not None:
            _check_out(args.report, "--report")
        gesture = load(args.gesture)
        if gesture.tool.kind != "scalpel":
            raise GestureError(f"{args.gesture}:1: offline tearing needs a scalpel gesture, "
                               f"got tool kind {gesture.tool.kind!r}")
        loaded = load_mesh(args.mesh)
    except (GestureError, MeshError, ValueError) as exc:
        print(f"lacero-server tear: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    cold = warm_up()
    _, report = tear_gesture(loaded.mesh, gesture, args.width, args.open, cold_start_ms=cold)
    report["mesh"] = str(args.mesh)
    report["gesture"] = str(args.gesture)
    save_mesh(loaded, loaded.mesh, args.out)
    if args.report is not None:
        write_atomic(args.report, (json.dumps(report, indent=1) + "\n").encode())
    print(f"torn {args.mesh}: {report['steps']} steps, p50 {report['p50_ms']:.3f} ms, "
          f"p99 {report['p99_ms']:.3f} ms; {report['faces_in']} -> {report['faces_out']} faces; "
          f"wrote {args.out}")
    return 0


def cmd_demo(args) -> int:
    from lacero_protocol.gesture import dumps

    from .demo import demo_gesture, summarize_tear
    from .mesh.default_tissue import slab
    from .mesh.io import save_mesh_arrays
    from .mesh.tissue import TissueMesh
    from .offline import tear_gesture
    from .tear.warmup import warm_up

    args.out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cold = warm_up()
    pos, faces = slab()
    mesh = TissueMesh(pos, faces)
    gesture = demo_gesture()
    (args.out_dir / "demo_gesture.jsonl").write_text(dumps(gesture))
    _, report = tear_gesture(mesh, gesture, args.width, cold_start_ms=cold)
    out = args.out_dir / "demo_torn.obj"
    save_mesh_arrays(mesh, out)
    (args.out_dir / "demo_report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(summarize_tear(report, mesh, gesture, out, time.perf_counter() - t0))
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.command == "tear":
        return cmd_tear(args)
    if args.command == "demo":
        return cmd_demo(args)
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
