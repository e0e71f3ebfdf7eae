"""``lacero-sim``: a simulated headset that replays recorded gestures against a Lacero server.

Commands:
    replay GESTURE [--session ID] [--mesh PATH] [--width W] [--speed X] [--json [--samples]] [zenoh flags]
    demo [--out-dir DIR]   start a server, replay the curved incision and a grab on the default tissue, show the
                           result
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

from lacero_protocol.cli_args import EXIT_BAD_INPUT, OneLineParser, finite_number

DEFAULT_BLADE = 0.02  # the blade a session's creator reports when its gesture has no scalpel


def build_parser() -> argparse.ArgumentParser:
    from lacero_protocol.zconf import DEFAULT_ENDPOINT, add_zenoh_arguments

    p = OneLineParser(prog="lacero-sim", description="Lacero simulated headset: replays recorded gestures.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    r = sub.add_parser("replay", help="replay a gesture against a server and check the mirror")
    r.add_argument("gesture", help="gesture file (JSON Lines), or the name of a shipped one: "
                   "straight, curved, zigzag, stop_and_go, long, grab, probe, tear_and_grab")
    r.add_argument("--session", default="default", help="session id (default 'default')")
    r.add_argument("--client", default=None, help="client id (default: a random one)")
    r.add_argument("--mesh", default=None, help="mesh file the server should load (default: built-in tissue)")
    r.add_argument("--width", type=finite_number("--width"), default=0.0, help="tear width in metres (default 0)")
    r.add_argument("--d", type=finite_number("--d", strict=True), default=None,
                   help="particle range of a new session in metres (default: the server's, 0.133 of the tissue)")
    r.add_argument("--speed", type=finite_number("--speed", strict=True), default=1.0,
                   help="replay speed factor (default 1)")
    r.add_argument("--join-timeout", type=finite_number("--join-timeout", strict=True), default=30.0,
                   help="seconds to keep retrying the join (default 30)")
    r.add_argument("--out", type=Path, help="write the mirror as an OBJ file at the end")
    r.add_argument("--json", action="store_true", help="print the report as one JSON object, last line")
    r.add_argument("--samples", action="store_true",
                   help="add every scalpel pose's latency (ms, in arrival order) to the report as latency_samples_ms")
    add_zenoh_arguments(r)
    r.set_defaults(connect_default=[DEFAULT_ENDPOINT])

    d = sub.add_parser("demo", help="start a server, replay the curved incision and a grab against it")
    d.add_argument("--out-dir", type=Path, default=Path("out"), help="where the torn mesh goes (default out/)")
    d.add_argument("--gesture", default="curved", help="shipped gesture or file (default curved)")
    d.add_argument("--width", type=finite_number("--width"), default=0.002, help="tear width (default 0.002 m)")
    return p


def _zenoh_config(args):
    """The zenoh.Config of the flags; raises what zenoh raises for a bad one (an endpoint that is none, say)."""
    import zenoh

    from lacero_protocol.zconf import config_entries

    conf = zenoh.Config.from_file(str(args.config)) if args.config else zenoh.Config()
    if not args.connect and not args.listen:
        args.connect = list(getattr(args, "connect_default", []))
    for key, value in config_entries(args):
        conf.insert_json5(key, value)
    return conf


def _load_gesture(name: str):
    from lacero_protocol.gesture import load

    from . import gestures
    if name in gestures.ALL:
        return load(gestures.path(name))
    if not Path(name).exists():
        from lacero_protocol.gesture import GestureError
        raise GestureError(f"{name}: no such gesture file, and no shipped gesture of that name (shipped: "
                           f"{', '.join(gestures.ALL)})")
    return load(name)


def run_replay(args) -> tuple[int, dict | None]:
    from lacero_protocol.gesture import GestureError
    from lacero_protocol.mirror import Mirror

    from .client import LaceroClient, ServerError
    from .replay import failed, replay

    try:
        gesture = _load_gesture(args.gesture)
        client_id = args.client or f"sim-{uuid.uuid4().hex[:8]}"
        from lacero_protocol.keys import check_id
        check_id(args.session, "--session")
        check_id(client_id, "--client")
    except (GestureError, ValueError) as exc:
        print(f"lacero-sim replay: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT, None
    if args.config and not Path(args.config).is_file():
        print(f"lacero-sim replay: -c {args.config}: no such zenoh configuration file", file=sys.stderr)
        return EXIT_BAD_INPUT, None
    import zenoh

    from lacero_protocol.zconf import zenoh_error_text
    try:
        conf = _zenoh_config(args)
    except Exception as exc:
        print(f"lacero-sim replay: bad zenoh configuration: {zenoh_error_text(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT, None
    try:
        zsession = zenoh.open(conf)
    except Exception as exc:
        print(f"lacero-sim replay: cannot open the zenoh session: {zenoh_error_text(exc)}", file=sys.stderr)
        return 1, None
    with zsession:
        client = LaceroClient(zsession, args.session, client_id)
        try:
            client.join(args.mesh, args.width, gesture.tool.blade_length or DEFAULT_BLADE, wait=args.join_timeout,
                        d=getattr(args, "d", None))
            mirror = Mirror(client.snapshot())
            gc.collect()
            gc.freeze()  # what is loaded lives as long as the replay: keep it out of the collector's passes
            replayer, report = replay(client, gesture, mirror, speed=args.speed)
        except (ServerError, TimeoutError) as exc:
            print(f"lacero-sim replay: {exc}", file=sys.stderr)
            client.close()
            return 1, None
        if getattr(args, "samples", False):
            report["latency_samples_ms"] = [round(x, 4) for x in replayer.stats.latency_ms]
        if args.out:
            replayer.mirror.write_obj(args.out)
            report["out"] = str(args.out)
        client.close()
    return (1 if failed(report) else 0), report


def print_report(report: dict) -> None:
    lat = report["latency_ms"]
    latency = (f"latency p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms"
               if lat["p50"] is not None else "no scalpel pose answered, so no pose-to-delta latency")
    frames = (f"{report['frames']} frames (mean {report['frame_bytes']['mean']} B, largest "
              f"{report['frame_bytes']['max']} B)" if report["frames"] else "no frames")
    rest = {True: "; the tissue came to rest", False: "; the tissue was still moving when the replay stopped",
            None: ""}[report["came_to_rest"]]
    print(f"replayed {report['poses']} poses ({report['active_poses']} active scalpel poses, "
          f"{report['tool_poses']} active grabber or probe poses) on session {report['session']}: "
          f"{report['deltas']} deltas and {frames} applied; {latency}; {report['bytes_up']} B up, "
          f"{report['bytes_down']} B down; {report['mismatches']} digest mismatches, {report['missing']} missing, "
          f"{report['resyncs']} resyncs{rest}")


def cmd_replay(args) -> int:
    code, report = run_replay(args)
    if report is not None:
        if args.json:
            print(json.dumps(report))
        else:
            print_report(report)
    return code


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


READY_TIMEOUT = 900.0  # s: a first start compiles the kernels (276 s measured on two slow cores)


def _wait_until_ready(server: subprocess.Popen, log_path: Path, timeout: float) -> bool:
    """Wait for the server's ``ready`` log line, saying every 30 s that it is still loading; False if the server
    exits first or the time runs out."""
    t0 = time.perf_counter()
    said = 0
    while time.perf_counter() - t0 < timeout:
        if "ready:" in log_path.read_text(errors="replace"):
            return True
        if server.poll() is not None:
            return False
        waited = time.perf_counter() - t0
        if waited >= said + 30:
            said += 30
            print(f"  ... the server is still loading its kernels ({said} s; a first start compiles them)",
                  flush=True)
        time.sleep(0.1)
    return False


def cmd_demo(args) -> int:
    """Start ``lacero-server serve`` on a free loopback port, replay against it, stop it."""
    exe = Path(sys.executable).with_name("lacero-server")
    if not exe.exists():
        print(f"lacero-sim demo: {exe} not found (run 'make setup')", file=sys.stderr)
        return 1
    args.out_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    print(f"starting lacero-server on {endpoint} (peer to peer, loopback, no router); its first start ever "
          "compiles the tear and soft-body kernels (1 to 5 minutes on two cores), later starts take about 1 s ...",
          flush=True)
    log_path = args.out_dir / "demo_server.log"
    t0 = time.perf_counter()
    with open(log_path, "w") as log_file:
        server = subprocess.Popen([str(exe), "serve", "-l", endpoint, "--idle-timeout", "60"],
                                  stdout=log_file, stderr=subprocess.STDOUT)
        try:
            if not _wait_until_ready(server, log_path, READY_TIMEOUT):
                print(f"lacero-sim demo: the server did not get ready; its log is {log_path}:", file=sys.stderr)
                print(log_path.read_text(errors="replace")[-2000:], file=sys.stderr)
                return 1
            common = dict(session="demo", mesh=None, width=args.width, speed=1.0, join_timeout=30.0, json=False,
                          mode="peer", connect=[endpoint], listen=None, config=None, multicast_scouting=False,
                          _listen_default=[], d=None)
            code, report = run_replay(argparse.Namespace(gesture=args.gesture, client="headset-1", out=None,
                                                         **common))
            soft = None
            if report is not None and code == 0:
                # a second headset pinches the tissue beside the incision, lifts it and lets go
                code, soft = run_replay(argparse.Namespace(gesture="grab", client="headset-2",
                                                           out=args.out_dir / "demo_torn.obj", **common))
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
    if report is None or soft is None:
        print(f"the replay failed; the server's log is in {log_path}", file=sys.stderr)
        return code or 1
    report["soft_body"] = soft
    (args.out_dir / "demo_report.json").write_text(json.dumps(report, indent=1) + "\n")
    lat = report["latency_ms"]
    print("\n".join([
        "Lacero networked demo: a simulated headset tears the built-in tissue through a server",
        "  tissue    built-in slab of skin, 12 x 8 x 1.5 cm (the server generates it; no mesh file)",
        f"  gesture   '{args.gesture}' replayed at its recorded 90 Hz: {report['poses']} poses, "
        f"{report['active_poses']} active, width {args.width * 1000:.1f} mm",
        f"  deltas    {report['deltas']} applied to the headset's mirror, each proven equal to the server's "
        f"state by its digest: {report['mismatches']} mismatches, {report['missing']} missing, "
        f"{report['resyncs']} resyncs",
        f"  latency   pose sent -> delta applied: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, "
        f"max {lat['max']:.2f} ms (a 90 Hz frame is 11.1 ms)",
        f"  traffic   {report['bytes_up']} bytes up, {report['bytes_down']} bytes down "
        f"(snapshot included)",
        "  soft body a second headset replays 'grab': it pinches the tissue 1 cm beside the incision, lifts it "
        "1.5 cm while pulling it 1 cm sideways, lets go;",
        f"            {soft['frames']} frames of moved vertices at 90 Hz (16-bit positions, mean "
        f"{soft['frame_bytes']['mean']} B, largest {soft['frame_bytes']['max']} B; the last, "
        f"{soft['frame_bytes']['last']} B, sends the resting shape exactly, as float32), "
        f"{soft['mismatches']} digest mismatches;",
        "            "
        + ("it sprang back and came to rest exactly where it was (same digest as before the grab)"
           if soft["digest"] == report["digest"] else "it has NOT come back to its torn rest shape"),
        f"  result    mirror has {soft['faces']} faces and {soft['vertices']} vertex slots (the tissue's vertices "
        f"and those the incision made), digest {soft['digest']}",
        f"  wrote     {soft['out']} (open it in any mesh viewer), {args.out_dir / 'demo_report.json'}, "
        f"{log_path}",
        f"  done in {time.perf_counter() - t0:.1f} s; the server has stopped",
    ]))
    return code


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.command == "replay":
        return cmd_replay(args)
    if args.command == "demo":
        return cmd_demo(args)
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
