"""``lacero-server``: the Lacero server's command line.

Commands:
    serve [-l ENDPOINT] [--mesh-root DIR] ...
        serve tissue sessions over Zenoh (see protocol/PROTOCOL.md).
    tear MESH GESTURE --width W --out OUT --report REPORT.json [--open DIST]
        tear a mesh file offline along a recorded gesture (no network).
    demo [--out-dir DIR]
        tear the built-in default tissue along a built-in curved stroke and show what happened.
    particles MESH --d D [--json] [--out FILE.json]
        decompose a mesh into soft-body particles (the seed's greedy range-d clustering) and time it.

Bad input gets one line naming the file (and line) and what is wrong, and exit code 2; nothing partial is
written.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
import warnings
from pathlib import Path

from lacero_protocol.cli_args import EXIT_BAD_INPUT, OneLineParser, finite_number


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="lacero-server", description="Lacero: networked soft-body tearing for VR (server).")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug detail")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    t = sub.add_parser("tear", help="tear a mesh file offline along a recorded gesture")
    t.add_argument("mesh", type=Path, help="mesh file (obj, ply, stl, off, glb)")
    t.add_argument("gesture", type=Path, help="gesture in JSON Lines (see protocol/PROTOCOL.md)")
    t.add_argument("--width", type=finite_number("--width"), default=0.0,
                   help="gap width in mesh units (metres); 0 splits along the cut, > 0 removes the gap (default 0)")
    t.add_argument("--open", type=finite_number("--open"), default=0.0, metavar="DIST",
                   help="push the lips of a width-0 tear apart by up to DIST each (default 0)")
    t.add_argument("--out", type=Path, required=True, help="torn mesh, written in the format of its suffix")
    t.add_argument("--report", type=Path, help="timing and size report (JSON)")

    sv = sub.add_parser("serve", help="serve tissue sessions over Zenoh")
    from lacero_protocol.zconf import DEFAULT_ENDPOINT, add_zenoh_arguments
    add_zenoh_arguments(sv, listen_default=[DEFAULT_ENDPOINT])
    sv.add_argument("--mesh-root", action="append", type=Path, metavar="DIR",
                    help="folder whose meshes clients may open (repeatable; default: the working folder)")
    sv.add_argument("--max-sessions", type=int, default=64, help="sessions per server (default 64)")
    sv.add_argument("--max-vertices", type=int, default=500_000, help="vertices per session (default 500000)")
    sv.add_argument("--idle-timeout", type=finite_number("--idle-timeout"), default=600.0,
                    help="seconds after which a session none of whose joined clients sent a message expires "
                         "(default 600; 0: never)")
    sv.add_argument("--max-message-bytes", type=int, default=1 << 20,
                    help="size cap of an incoming message (default 1 MiB)")
    sv.add_argument("--run-for", type=finite_number("--run-for"), default=0.0,
                    help="stop after this many seconds (default 0: until interrupted)")
    sv.add_argument("--physics-rate", type=finite_number("--physics-rate", 10.0), default=90.0,
                    help="soft-body steps and frames per second of a new session (default 90)")

    pa = sub.add_parser("particles", help="decompose a mesh into soft-body particles and time it")
    pa.add_argument("mesh", type=Path, help="mesh file (obj, ply, stl, off, glb)")
    pa.add_argument("--d", type=finite_number("--d", strict=True), required=True,
                    help="particle range in mesh units (metres)")
    pa.add_argument("--repeat", type=int, default=7, help="timed decompositions, median reported (>= 5; default 7)")
    pa.add_argument("--out", type=Path, help="write the decomposition (seeds, centroids, members) as JSON")
    pa.add_argument("--json", action="store_true", help="print the summary as one JSON object, last line")

    d = sub.add_parser("demo", help="tear the built-in default tissue and report")
    d.add_argument("--out-dir", type=Path, default=Path("out"), help="where the torn mesh goes (default out/)")
    d.add_argument("--width", type=finite_number("--width"), default=0.002,
                   help="gap width of the demo tear in metres (default 0.002)")
    return p


def _fail(command: str, exc: Exception) -> int:
    """Print ``exc`` as the one line bad input gets (a library's message may hold line breaks); an OSError is
    a file that could not be written."""
    text = str(exc)
    if isinstance(exc, OSError):
        text = f"{exc.filename or 'output'}: cannot write ({exc.strerror or exc})"
    print(f"lacero-server {command}: {' '.join(text.split())}", file=sys.stderr)
    return EXIT_BAD_INPUT


@contextlib.contextmanager
def _quiet():
    """No library warnings while a file is read: a bad file gets its one line, not their lines before it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def _check_out(path: Path, what: str) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{path}: the folder for {what} does not exist")
    if path.is_dir():
        raise ValueError(f"{path}: {what} names a folder, not a file")


def cmd_tear(args) -> int:
    from lacero_protocol.gesture import GestureError, load

    from .mesh.io import MeshError, encode_mesh, load_mesh, write_all_atomic
    from .offline import check_tearable, tear_gesture
    from .skin.glbio import encode_skinned, load_skinned, skinned_document
    from .tear.warmup import freeze_loaded, warm_up

    try:
        suffix = args.out.suffix.lower().lstrip(".")
        if suffix not in ("obj", "ply", "stl", "off", "glb"):
            raise ValueError(f"{args.out}: unsupported output format {args.out.suffix!r} "
                             "(use .obj, .ply, .stl, .off or .glb)")
        _check_out(args.out, "--out")
        if args.report is not None:
            _check_out(args.report, "--report")
            if args.report.resolve() == args.out.resolve():
                raise ValueError(f"{args.report}: --report names the same file as --out")
        if args.open > 0 and args.width > 0:
            raise ValueError("--open pushes apart the lips of a width-0 tear; a tear with a --width has a gap "
                             "instead (use one of them)")
        gesture = load(args.gesture)
        try:
            check_tearable(gesture)
        except ValueError as exc:
            raise GestureError(f"{args.gesture}: {exc}") from None
        with _quiet():
            document = skinned_document(args.mesh)
            skinned = document is not None
            if skinned and suffix != "glb":
                raise ValueError(f"{args.out}: {args.mesh} is a skinned model, which is written as .glb")
            loaded = load_skinned(args.mesh, document) if skinned else load_mesh(args.mesh)
    except (GestureError, MeshError, ValueError) as exc:
        return _fail("tear", exc)
    cold = warm_up()
    freeze_loaded()
    _, report = tear_gesture(loaded.mesh, gesture, args.width, args.open, cold_start_ms=cold)
    report["mesh"] = str(args.mesh)
    report["gesture"] = str(args.gesture)
    report["skinned"] = skinned
    # the mesh and the report appear together or not at all
    try:
        files = [(args.out, (encode_skinned if skinned else encode_mesh)(loaded, loaded.mesh, args.out))]
        if args.report is not None:
            files.append((args.report, (json.dumps(report, indent=1) + "\n").encode()))
        write_all_atomic(files)
    except (MeshError, OSError) as exc:
        return _fail("tear", exc)
    steps = f"{report['steps']} step{'' if report['steps'] == 1 else 's'}"
    print(f"torn {args.mesh}: {steps}, p50 {report['p50_ms']:.3f} ms, "
          f"p99 {report['p99_ms']:.3f} ms; {report['faces_in']} -> {report['faces_out']} faces; "
          f"wrote {args.out}")
    return 0


def cmd_particles(args) -> int:
    import numpy as np

    from .mesh.io import MeshError, load_mesh, write_atomic
    from .softbody.particles import decompose, referenced_vertices

    try:
        if args.repeat < 5:
            raise ValueError(f"--repeat must be at least 5, got {args.repeat}")
        if args.out is not None:
            _check_out(args.out, "--out")
        with _quiet():
            mesh = load_mesh(args.mesh).mesh
    except (MeshError, ValueError) as exc:
        return _fail("particles", exc)
    n = mesh.vertex_count
    pos = np.ascontiguousarray(mesh.vertex_pos[:n])
    use = referenced_vertices(mesh.face_vert, mesh.face_alive, n) > 0
    t0 = time.perf_counter()
    dec = decompose(pos, use, args.d)  # warm-up: compiles, or loads the kernels from numba's cache
    warm_ms = (time.perf_counter() - t0) * 1e3
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        dec = decompose(pos, use, args.d)
        times.append((time.perf_counter() - t0) * 1e3)
    counts = dec.count
    summary = {"mesh": str(args.mesh), "vertices": int(use.sum()), "d": args.d, "particles": dec.particle_count,
               "ms": round(float(np.median(times)), 4), "ms_min": round(min(times), 4),
               "warm_up_ms": round(warm_ms, 1), "members_min": int(counts.min()), "members_max": int(counts.max()),
               "memberships_per_vertex": round(float(dec.vm_n[use].mean()), 3)}
    if args.out is not None:
        try:
            write_atomic(args.out, json.dumps(dec.to_json()).encode())
        except OSError as exc:
            return _fail("particles", exc)
        summary["out"] = str(args.out)
    if args.json:
        print(json.dumps(summary))
    else:
        lo, hi, per = summary["members_min"], summary["members_max"], summary["memberships_per_vertex"]
        each = f"{lo} vert{'ex' if hi == 1 else 'ices'}" if lo == hi else f"{lo}-{hi} vertices"
        print(f"{summary['vertices']} vertices -> {summary['particles']} particles at d = {args.d:g} "
              f"({each} each, {per:g} particle{'' if per == 1 else 's'} per vertex on average)")
        print(f"decomposition: median {summary['ms']:.3f} ms over {args.repeat} runs "
              f"(first run {warm_ms:.0f} ms, compile or cache load included)")
    return 0


def cmd_demo(args) -> int:
    from lacero_protocol.gesture import dumps

    from .demo import demo_gesture, summarize_tear
    from .mesh.default_tissue import slab
    from .mesh.io import save_mesh_arrays
    from .mesh.tissue import TissueMesh
    from .offline import tear_gesture
    from .tear.warmup import freeze_loaded, warm_up

    args.out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print("loading the tear kernels (the first run on a machine compiles them: 3 to 5 minutes on two cores) ...",
          flush=True)
    cold = warm_up()
    pos, faces = slab()
    mesh = TissueMesh(pos, faces)
    gesture = demo_gesture()
    (args.out_dir / "offline_gesture.jsonl").write_text(dumps(gesture))
    freeze_loaded()
    _, report = tear_gesture(mesh, gesture, args.width, cold_start_ms=cold)
    out = args.out_dir / "offline_torn.obj"
    save_mesh_arrays(mesh, out)
    (args.out_dir / "offline_report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(summarize_tear(report, mesh, gesture, out, time.perf_counter() - t0))
    return 0


def cmd_serve(args) -> int:
    import signal
    import threading

    import zenoh

    from lacero_protocol.zconf import config_entries, zenoh_error_text

    from .service.server import Server, ServerConfig
    from .tear.warmup import freeze_loaded, warm_up

    log = logging.getLogger("lacero.server")
    for flag in ("max_sessions", "max_vertices", "max_message_bytes"):
        if getattr(args, flag) < 1:
            print(f"lacero-server serve: --{flag.replace('_', '-')} must be at least 1", file=sys.stderr)
            return EXIT_BAD_INPUT
    roots = args.mesh_root or [Path.cwd()]
    for r in roots:
        if not r.is_dir():
            print(f"lacero-server serve: --mesh-root {r}: not a folder", file=sys.stderr)
            return EXIT_BAD_INPUT
    if args.config and not Path(args.config).is_file():
        print(f"lacero-server serve: -c {args.config}: no such zenoh configuration file", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        conf = zenoh.Config.from_file(str(args.config)) if args.config else zenoh.Config()
        for key, value in config_entries(args):
            conf.insert_json5(key, value)
    except Exception as exc:
        print(f"lacero-server serve: bad zenoh configuration: {zenoh_error_text(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    t0 = time.perf_counter()
    log.info("loading the tear and soft-body kernels: the first start on a machine compiles them (3 to 5 minutes "
             "on two cores), later starts read them from the cache in about a second")
    cold = warm_up()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        zsession = zenoh.open(conf)
    except Exception as exc:
        print(f"lacero-server serve: cannot open the zenoh session: {zenoh_error_text(exc)}", file=sys.stderr)
        return 1
    with zsession:
        server = Server(zsession, ServerConfig(mesh_roots=roots, max_sessions=args.max_sessions,
                                               max_vertices=args.max_vertices, idle_timeout=args.idle_timeout,
                                               max_message_bytes=args.max_message_bytes,
                                               physics_rate=args.physics_rate))
        freeze_loaded()  # numba's and zenoh's objects out of the collector's full passes
        listen = args.listen if args.listen is not None else args._listen_default
        log.info("ready: serving lacero/v1 sessions (mode %s, listening on %s; kernels loaded in %.0f ms, "
                 "up in %.2f s)", args.mode, ", ".join(listen) or "nothing", cold, time.perf_counter() - t0)
        stop.wait(args.run_for if args.run_for > 0 else None)
        server.close()
    log.info("stopped")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.verbose:  # trimesh logs what it does to a file ("triangulating faces") at INFO
        logging.getLogger("trimesh").setLevel(logging.WARNING)
    if args.command == "tear":
        return cmd_tear(args)
    if args.command == "demo":
        return cmd_demo(args)
    if args.command == "serve":
        return cmd_serve(args)
    if args.command == "particles":
        return cmd_particles(args)
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
