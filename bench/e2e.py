#!/usr/bin/env python
"""End-to-end benchmark: pose sent to delta applied over Zenoh, against a raw Zenoh round trip of the same size.

Everything runs on loopback (127.0.0.1), peer to peer with no router, each party in its own process:

* ``lacero-server serve -l ENDPOINT --mesh-root <repo>/../shared/models`` (one server for the whole run; every
  replay uses a fresh session, so it tears an untouched mesh);
* ``lacero-sim replay GESTURE -e ENDPOINT --json --session ...`` for each replay;
* for the yardstick, an echo process (this script, ``--role echo``: a subscriber on ``rtt/ping`` whose callback
  republishes the payload on ``rtt/pong`` with an express publisher) and a pinger (``--role ping``: puts a
  payload, its ``rtt/pong`` callback enqueues ``perf_counter()``, the main thread waits on the queue, then
  sleeps to the next 90 Hz tick).

Steps:

1. Join + snapshot bytes: an in-process ``LaceroClient`` joins a probe session of each mesh (same session-id and
   client-id lengths as the replays) and fetches the snapshot; its ``bytes_down`` is what a replay's
   ``bytes_down`` holds besides deltas. Probe sessions are closed again.
2. Typical delta size: one replay of ``long`` on the default tissue; (bytes_down - join+snapshot) / deltas.
   This replay is not used for the latency figures (it is also the server's first session).
3. Rounds (``--reps``, default 3), each: a pinger run (20-sample warm-up, then its share of ``--rtt-samples``)
   with a payload of the typical delta size, a replay of ``long`` on the default tissue, a replay of a generated
   continuous tear across bunny_3365's back. Interleaving keeps a change in machine load from skewing the
   ratios. Round trips are concatenated over the rounds.
   Each round also replays ``long`` on a fresh default tissue beside a busy neighbour: another session of the
   same server, started 1.5 s before, tearing ``long`` six times over at width 4 mm and twice its recorded speed
   (180 poses a second, a separate ``lacero-sim`` process). Its latency against the plain ``long`` replays of
   the same rounds is the figure for "a busy session does not slow another" (the tests show the sessions'
   workers are independent; how much the shared CPU costs is measured here, not asserted there).
4. Replay figures: each replay runs with ``--json --samples``, so per mesh the latency p50 and p99 are taken over
   all runs' samples pooled, as the round trips are (one replay of bunny_3365 has 91 samples: its own nearest-rank
   p99 is its maximum, a deeper tail than the raw RTT's p99). The per-run p50s and p99s are kept beside them; for
   arrival_ms and server_ms, which the report gives only as percentiles, the median of the runs' p50s and the max
   of their p99s.

The bunny gesture (blade vertical, q = identity, so the tool's +y is the mesh's +y; tip at y = 0.15, blade
0.35 long; x = -0.2 + 0.02 sin(20 z), z from -0.01 to 0.17 in 2 mm steps at 90 Hz, one inactive sample at
either end) is the same stroke as bench/tear.py's 2 mm case. It is skipped, with a line saying why, when
``<repo>/../shared/models/bunny_3365.obj`` is absent.

Percentiles are nearest-rank. Writes bench/results/e2e.json; the last line of stdout is the same JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

RATE_HZ = 90.0
PING_KEY = "rtt/ping"
PONG_KEY = "rtt/pong"
CLIENT_ID = "e2e-headset"  # the same for the probes and the replays, so the Joined replies have equal size

# bunny stroke (as bench/tear.py's 2 mm case)
BUNNY = "bunny_3365"
BUNNY_BLADE = 0.35
BUNNY_TIP_Y = 0.15
BUNNY_Z0, BUNNY_Z1, BUNNY_STEP = -0.01, 0.17, 0.002
IDENTITY_Q = (0.0, 0.0, 0.0, 1.0)

TARGETS = {
    "ratio_p50": 3.0,  # our p50 / raw zenoh p50
    "ratio_p99": 4.0,  # our p99 / raw zenoh p99
    "bunny_mean_delta_bytes": 4096,  # deltas of a continuous tear of bunny_3365, mean, <= 4 KB (KiB)
    "neighbour_ratio_p50": 1.5,  # long's p50 beside a busy session / long's p50 alone (same rounds)
}
NEIGHBOUR_COPIES, NEIGHBOUR_SPEED, NEIGHBOUR_WIDTH, NEIGHBOUR_LEAD_S = 6, 2.0, 0.004, 1.5

SERVER_RUN_FOR = 300.0  # the server and the echo stop by themselves after this, should this script die hard
CHILD_RUN_FOR = 300.0


def _exe(name: str) -> Path:
    return Path(sys.executable).with_name(name)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(connect=None, listen=None):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


# -- child roles: echo and pinger ------------------------------------------------------------------------------


def role_echo(args) -> int:
    """Listen on the endpoint; republish every rtt/ping payload on rtt/pong from the subscriber's callback."""
    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(listen=[args.endpoint])) as z:
        pub = z.declare_publisher(PONG_KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=True)

        def on_ping(sample):
            pub.put(sample.payload)

        sub = z.declare_subscriber(PING_KEY, on_ping)
        print("ready", flush=True)
        stop.wait(args.run_for)
        sub.undeclare()
        pub.undeclare()
    return 0


def role_ping(args) -> int:
    """Connect to the echo; warm up, then time ``count`` round trips of ``size`` bytes paced at 90 Hz.

    Prints one JSON line: rtt_ms (put -> pong callback), wake_ms (put -> main thread woken by the queue), lost.
    """
    import zenoh

    size = max(8, args.size)
    pongs: queue.Queue = queue.Queue()
    pad = bytes(size - 8)

    def on_pong(sample):
        t = time.perf_counter()
        pongs.put((t, sample.payload.to_bytes()))

    out = {"size": size, "rtt_ms": [], "wake_ms": [], "lost": 0, "stale": 0}
    with zenoh.open(zenoh_config(connect=[args.endpoint])) as z:
        pub = z.declare_publisher(PING_KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        sub = z.declare_subscriber(PONG_KEY, on_pong)
        # handshake: ping until the echo answers (connection up, both declarations propagated)
        t_hs = time.perf_counter()
        deadline = t_hs + args.handshake_timeout
        seq = 1 << 62
        answered = False
        while time.perf_counter() < deadline and not answered:
            pub.put(struct.pack("<Q", seq) + pad)
            try:
                _, data = pongs.get(timeout=0.1)
                answered = True
            except queue.Empty:
                pass
        if not answered:
            print(json.dumps({"error": f"no pong from the echo within {args.handshake_timeout:g} s"}), flush=True)
            return 1
        time.sleep(0.05)
        while not pongs.empty():
            pongs.get_nowait()
        out["handshake_s"] = round(time.perf_counter() - t_hs, 3)

        period = 1.0 / RATE_HZ
        t0 = time.perf_counter()
        total = args.warmup + args.count
        for i in range(total):
            due = t0 + i * period
            while (wait := due - time.perf_counter()) > 0:
                time.sleep(wait)
            payload = struct.pack("<Q", i) + pad
            t_send = time.perf_counter()
            pub.put(payload)
            got = None
            limit = t_send + args.pong_timeout
            while got is None:
                try:
                    t_cb, data = pongs.get(timeout=max(0.0, limit - time.perf_counter()))
                except queue.Empty:
                    break
                if struct.unpack_from("<Q", data)[0] == i:
                    got = t_cb
                else:
                    out["stale"] += 1
            t_wake = time.perf_counter()
            if got is None:
                out["lost"] += 1
                continue
            if i >= args.warmup:
                out["rtt_ms"].append((got - t_send) * 1e3)
                out["wake_ms"].append((t_wake - t_send) * 1e3)
        sub.undeclare()
        pub.undeclare()
    print(json.dumps(out), flush=True)
    return 0


# -- the parent: processes -------------------------------------------------------------------------------------


class Procs:
    """Long-lived children (server, echo); :meth:`stop_all` ends each: SIGTERM, wait with timeout, kill."""

    def __init__(self):
        self.items: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, cmd: list[str], log_path: Path) -> subprocess.Popen:
        fh = open(log_path, "w")
        try:
            p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        finally:
            fh.close()
        self.items.append((name, p))
        return p

    def stop_all(self) -> dict:
        codes = {}
        for name, p in reversed(self.items):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            codes[name] = p.returncode
        self.items.clear()
        return codes


def wait_for_line(p: subprocess.Popen, log_path: Path, needle: str, timeout: float) -> float:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if needle in log_path.read_text(errors="replace"):
            return time.perf_counter() - t0
        if p.poll() is not None:
            raise RuntimeError(f"{log_path.name}: the process exited ({p.returncode}) before {needle!r}:\n"
                               + log_path.read_text(errors="replace")[-2000:])
        time.sleep(0.05)
    raise RuntimeError(f"{log_path.name}: no {needle!r} within {timeout:g} s")


def last_json_line(text: str):
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                return None
    return None


def run_ping(endpoint: str, size: int, count: int, warmup: int) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--role", "ping", "--endpoint", endpoint,
           "--size", str(size), "--count", str(count), "--warmup", str(warmup)]
    budget = 20.0 + (count + warmup) * (1.0 / RATE_HZ + 0.05)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=budget)
    res = last_json_line(r.stdout)
    if r.returncode != 0 or res is None or "error" in res:
        raise RuntimeError(f"pinger failed (exit {r.returncode}): {res}\n{r.stderr[-2000:]}")
    return res


def run_replay(endpoint: str, gesture: str, session: str, mesh: str | None, timeout: float = 60.0) -> dict:
    cmd = [str(_exe("lacero-sim")), "replay", gesture, "-e", endpoint, "--json", "--samples", "--session", session,
           "--client", CLIENT_ID, "--join-timeout", "20"]
    if mesh:
        cmd += ["--mesh", mesh]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    rep = last_json_line(r.stdout)
    if rep is None:
        raise RuntimeError(f"lacero-sim replay {gesture} on {session} gave no report (exit {r.returncode}):\n"
                           f"{r.stderr[-2000:]}")
    rep["exit_code"] = r.returncode
    rep["wall_s"] = round(time.perf_counter() - t0, 2)
    if r.stderr.strip():
        rep["stderr"] = r.stderr.strip()[-1000:]
    return rep


def neighbour_gesture(path: Path) -> None:
    """``long`` NEIGHBOUR_COPIES times over, one copy after another (each begins and ends inactive)."""
    from lacero_sim.gestures import path as gesture_path

    header, *samples = gesture_path("long").read_text().splitlines()
    rows = [json.loads(line) for line in samples]
    span = rows[-1]["t"] - rows[0]["t"] + 1.0 / RATE_HZ
    out = [header]
    for k in range(NEIGHBOUR_COPIES):
        out += [json.dumps({**r, "t": round(r["t"] + k * span, 6)}) for r in rows]
    path.write_text("\n".join(out) + "\n")


def run_beside_busy(endpoint: str, gesture: Path, r: int) -> tuple[dict, dict]:
    """(the replay of ``long`` beside a busy neighbour, the neighbour's own report and whether it outlasted)."""
    cmd = [str(_exe("lacero-sim")), "replay", str(gesture), "-e", endpoint, "--json", "--session",
           f"e2e-busy-{r % 10}", "--client", CLIENT_ID, "--join-timeout", "20", "--width", str(NEIGHBOUR_WIDTH),
           "--speed", str(NEIGHBOUR_SPEED)]
    busy = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(NEIGHBOUR_LEAD_S)
        rep = run_replay(endpoint, "long", f"e2e-near-{r % 10}", None)
        outlasted = busy.poll() is None
        out, err = busy.communicate(timeout=120)
    finally:
        if busy.poll() is None:
            busy.kill()
            busy.wait()
    neighbour = last_json_line(out) or {"error": f"no report (exit {busy.returncode}): {err[-500:]}"}
    keep = ("deltas", "active_poses", "mismatches", "missing", "latency_ms")
    return rep, {**{k: neighbour.get(k) for k in keep}, "exit_code": busy.returncode, "outlasted": outlasted}


def probe_join_snapshot(endpoint: str, sessions: dict[str, str | None], blade: dict[str, float]) -> dict:
    """bytes_down of join + snapshot for each (probe session id -> mesh), via an in-process LaceroClient;
    each probe session is closed afterwards."""
    import zenoh

    from lacero_sim.client import LaceroClient

    out = {}
    with zenoh.open(zenoh_config(connect=[endpoint])) as z:
        for sid, mesh in sessions.items():
            c = LaceroClient(z, sid, CLIENT_ID)
            try:
                joined = c.join(mesh, 0.0, blade[sid], wait=20.0)
                after_join = c.bytes_down
                snap = c.snapshot()
                out[sid] = {"join_bytes": after_join, "snapshot_bytes": c.bytes_down - after_join,
                            "join_snapshot_bytes": c.bytes_down, "vertices": int(joined.vertex_count),
                            "faces": int(joined.face_count), "snapshot_faces": int(len(snap.face_ids))}
                c.control("close")
            finally:
                c.close()
    return out


# -- the bunny gesture -----------------------------------------------------------------------------------------


def bunny_gesture_lines() -> list[str]:
    n = int(round((BUNNY_Z1 - BUNNY_Z0) / BUNNY_STEP)) + 1
    pts = []
    for i in range(n):
        z = BUNNY_Z0 + i * BUNNY_STEP
        pts.append((-0.2 + 0.02 * math.sin(20.0 * z), BUNNY_TIP_Y, z))
    samples = [(pts[0], False)] + [(p, True) for p in pts] + [(pts[-1], False)]
    lines = [json.dumps({"format": "lacero-gesture", "version": 1,
                         "tool": {"kind": "scalpel", "blade_length": BUNNY_BLADE}})]
    for i, (p, active) in enumerate(samples):
        lines.append(json.dumps({"t": round(i / RATE_HZ, 6), "p": [round(c, 7) for c in p], "q": list(IDENTITY_Q),
                                 "active": active}))
    return lines


# -- figures ---------------------------------------------------------------------------------------------------


def combine(reports: list[dict], join_snapshot_bytes: int) -> dict:
    """Latency percentiles over the runs' samples pooled; for arrival and server time (percentiles only in the
    reports) the median of the runs' p50s and the max of their p99s; totals per run; mean delta size per run."""
    def med(key, sub):
        return round(statistics.median(r[key][sub] for r in reports), 3)

    def mx(key, sub):
        return round(max(r[key][sub] for r in reports), 3)

    sizes = [(r["bytes_down"] - join_snapshot_bytes) / r["deltas"] if r["deltas"] else None for r in reports]
    pooled = [x for r in reports for x in r["latency_samples_ms"]]
    return {
        "runs": len(reports),
        "combined_as": "latency: nearest rank over all runs' samples pooled; arrival, server: median of per-run "
                       "p50s, max of per-run p99s",
        "latency_ms": {"p50": round(common.nearest_rank(pooled, 50), 3),
                       "p99": round(common.nearest_rank(pooled, 99), 3), "max": mx("latency_ms", "max"),
                       "n": len(pooled), "median_of_run_p50s": med("latency_ms", "p50"),
                       "max_of_run_p99s": mx("latency_ms", "p99")},
        "arrival_ms": {"p50": med("arrival_ms", "p50"), "p99": mx("arrival_ms", "p99")},
        "server_ms": {"p50": med("server_ms", "p50"), "p99": mx("server_ms", "p99")},
        "per_run_latency_ms": [r["latency_ms"] for r in reports],
        "active_poses": [r["active_poses"] for r in reports],
        "deltas": [r["deltas"] for r in reports],
        "mismatches": [r["mismatches"] for r in reports],
        "missing": [r["missing"] for r in reports],
        "resyncs": [r["resyncs"] for r in reports],
        "duplicates": [r["duplicates"] for r in reports],
        "digest_full_check": [r["digest_full_check"] for r in reports],
        "exit_codes": [r["exit_code"] for r in reports],
        "bytes_down": [r["bytes_down"] for r in reports],
        "bytes_up": [r["bytes_up"] for r in reports],
        "join_snapshot_bytes": join_snapshot_bytes,
        "mean_delta_bytes_per_run": [round(s, 1) if s is not None else None for s in sizes],
        "mean_delta_bytes": round(statistics.mean(s for s in sizes if s is not None), 1) if any(
            s is not None for s in sizes) else None,
        "faces_after": sorted({r["faces"] for r in reports}),
        "digests_after": sorted({r["digest"] for r in reports}),
        "replay_wall_s": [r["wall_s"] for r in reports],
    }


def git_state() -> dict:
    """HEAD and the paths changed in the working tree (read only), since the tree may change between runs."""
    def git(*a):
        r = subprocess.run(["git", *a], cwd=str(common.REPO), capture_output=True, text=True, timeout=10)
        return r.stdout.rstrip() if r.returncode == 0 else None  # (porcelain lines start with a space)
    try:
        status = git("status", "--porcelain")
        return {"head": git("rev-parse", "--short", "HEAD"),
                "changed": [ln[3:] for ln in (status or "").splitlines()
                            if not ln[3:].startswith("bench/results")]}
    except (OSError, subprocess.SubprocessError) as exc:
        return {"error": str(exc)}


def breakdown(paced_hz: float | None) -> dict:
    """In one process, no network: the server's work per pose (decode the pose, Session.handle_pose, which
    tears, builds and encodes the delta) and the client's (decode the delta, Mirror.apply), for ``long`` on the
    default tissue, back to back or with a sleep of 1/paced_hz before each pose (as at 90 Hz)."""
    from lacero_protocol.messages import Delta, Pose, decode
    from lacero_protocol.mirror import Mirror
    from lacero_server.service.server import default_tissue
    from lacero_server.service.session import Session, SessionLimits
    from lacero_sim.gestures import load

    g = load("long")
    published: list = []
    s = Session("e2e-breakdown", default_tissue, 0.0, g.tool.blade_length, published.append, SessionLimits())
    s.admit("e2e")  # as a join does
    try:
        mirror = Mirror(decode(s.snapshot().encode(), max_bytes=1 << 30))
        server, client, bad = [], [], 0
        for seq, smp in enumerate(g.samples, start=1):
            if paced_hz:
                time.sleep(1.0 / paced_hz)
            data = Pose("e2e", seq, time.time(), "scalpel", smp.p, smp.q, smp.active).encode()
            n0 = len(published)
            t0 = time.perf_counter()
            s.handle_pose(decode(data, expect=Pose), t0)
            s._finish_tear()  # the particle-map update for the tear (the worker runs it once the delta is out)
            t1 = time.perf_counter()
            if len(published) > n0:
                server.append((t1 - t0) * 1e3)
                t2 = time.perf_counter()
                ok = mirror.apply(decode(published[-1], max_bytes=1 << 30, expect=Delta))
                client.append((time.perf_counter() - t2) * 1e3)
                bad += not ok
    finally:
        s.stop()
    return {"paced_hz": paced_hz, "server_pose_ms": common.summary(server),
            "client_delta_ms": common.summary(client), "digest_mismatches": bad}


def fmt(x, unit="ms", digits=3):
    if x is None:
        return "n/a"
    return f"{x:.{digits}f} {unit}".rstrip()


def build_table(res: dict) -> tuple[list, dict]:
    rows, checks = [], {}

    def info(figure, value):
        rows.append((figure, value, "-", "info"))

    def check(figure, key, value, target, unit="", digits=2, shown=None):
        v = common.verdict(value, target)
        rows.append((figure, shown if shown is not None else fmt(value, unit, digits),
                     f"<= {target:g} {unit}".rstrip(), v))
        checks[key] = {"value": value, "target": target, "result": v}

    rtt = res["raw_zenoh"]
    for name, why in res.get("skipped", {}).items():
        rows.append((f"{name}: all figures", f"skipped ({why})", "-", "n/a"))
    info("typical delta size (long, default tissue)", f"{res['typical_delta_bytes']} B")
    info(f"raw zenoh RTT p50 ({rtt['payload_bytes']} B, 90 Hz, n={rtt['n']})", fmt(rtt["p50_ms"]))
    info(f"raw zenoh RTT p99 ({rtt['payload_bytes']} B, 90 Hz, n={rtt['n']})", fmt(rtt["p99_ms"]))
    info("raw zenoh RTT max", fmt(rtt["max_ms"]))
    for tag, label in (("slab", "default tissue, long"), (BUNNY, f"{BUNNY}, back stroke")):
        m = res.get(tag)
        if not m:
            continue
        lat = m["latency_ms"]
        info(f"{label}: latency p50 ({m['runs']} runs pooled, n={lat['n']})", fmt(lat["p50"]))
        info(f"{label}: latency p99 ({m['runs']} runs pooled, n={lat['n']})", fmt(lat["p99"]))
        info(f"{label}: latency max", fmt(lat["max"]))
        info(f"{label}: arrival p50 / p99", f"{m['arrival_ms']['p50']:.3f} / {m['arrival_ms']['p99']:.3f} ms")
        info(f"{label}: server p50 / p99", f"{m['server_ms']['p50']:.3f} / {m['server_ms']['p99']:.3f} ms")
        info(f"{label}: deltas / active poses per run", f"{m['deltas']} / {m['active_poses']}")
        bad = sum(m["mismatches"]) + sum(m["missing"])
        check(f"{label}: mismatches + missing, all runs (sanity)", f"{tag}_mismatches_missing", bad, 0,
              shown=f"{sum(m['mismatches'])} + {sum(m['missing'])}")
        info(f"{label}: bytes down per run (join + snapshot {m['join_snapshot_bytes']} B incl.)",
             ", ".join(str(b) for b in sorted(set(m["bytes_down"]))) + " B")
        if tag == BUNNY:
            check(f"{label}: mean delta size", "bunny_mean_delta_bytes", m["mean_delta_bytes"],
                  TARGETS["bunny_mean_delta_bytes"], unit="B", digits=0)
        else:
            info(f"{label}: mean delta size", fmt(m["mean_delta_bytes"], "B", 0))
        r = res["ratios"][tag]
        if m["runs"] > 1:
            info(f"{label}: per-run latency p99", ", ".join(f"{x['p99']:.2f}" for x in m["per_run_latency_ms"])
                 + " ms")
        check(f"{label}: latency p50 / raw RTT p50", f"{tag}_ratio_p50", r["p50"], TARGETS["ratio_p50"])
        check(f"{label}: latency p99 / raw RTT p99", f"{tag}_ratio_p99", r["p99"], TARGETS["ratio_p99"])
    m = res.get("beside_busy")
    if m:
        label = "default tissue, long, beside a busy session"
        lat, r = m["latency_ms"], res["ratios"]["beside_busy"]
        info(f"{label}: latency p50 / p99 ({m['runs']} runs pooled, n={lat['n']})",
             f"{lat['p50']:.3f} / {lat['p99']:.3f} ms")
        nb = m["neighbours"]
        info("the busy session: deltas per run, all outlasted the replay beside it",
             f"{', '.join(str(x['deltas']) for x in nb)}; {all(x['outlasted'] for x in nb)}")
        bad = sum(m["mismatches"]) + sum(m["missing"]) + sum((x["mismatches"] or 0) + (x["missing"] or 0) for x in nb)
        check(f"{label}: mismatches + missing, both sessions (sanity)", "beside_busy_mismatches_missing", bad, 0,
              shown=str(bad))
        check(f"{label}: latency p50 / alone p50", "neighbour_ratio_p50", r["p50"], TARGETS["neighbour_ratio_p50"])
        info(f"{label}: latency p99 / alone p99", f"{r['p99']:.2f}")
    for b in res.get("breakdown", {}).get("cases", []):
        how = f"paced {b['paced_hz']:g} Hz" if b["paced_hz"] else "back to back"
        info(f"in-process, no network, long ({how}): server pose work p50 / p99",
             f"{b['server_pose_ms']['p50_ms']:.3f} / {b['server_pose_ms']['p99_ms']:.3f} ms")
        info(f"in-process, no network, long ({how}): client decode + Mirror.apply p50 / p99",
             f"{b['client_delta_ms']['p50_ms']:.3f} / {b['client_delta_ms']['p99_ms']:.3f} ms")
    return rows, checks


def notes(res: dict) -> list[str]:
    out = []
    rtt = res["raw_zenoh"]
    out.append(f"raw RTT is put -> pong callback, payload {rtt['payload_bytes']} B both ways (the echo republishes "
               f"it); put -> main thread woken: p50 {rtt['wake']['p50_ms']:.3f} ms, "
               f"p99 {rtt['wake']['p99_ms']:.3f} ms; "
               f"{rtt['lost']} lost, {rtt['stale']} stale pongs")
    for tag in ("slab", BUNNY):
        m = res.get(tag)
        if not m:
            continue
        n, lat = min(m["active_poses"]), m["latency_ms"]
        if max(1, math.ceil(0.99 * n)) == n:
            out.append(f"{tag}: one replay has {n} latency samples, so its own nearest-rank p99 is its maximum; "
                       f"the p99 above is rank {math.ceil(0.99 * lat['n'])} of the {lat['n']} pooled samples (the "
                       f"raw RTT p99 is rank {math.ceil(0.99 * rtt['n'])} of {rtt['n']}); the largest per-run p99 "
                       f"was {lat['max_of_run_p99s']:.3f} ms")
        if any(c != 0 for c in m["exit_codes"]):
            out.append(f"{tag}: lacero-sim replay exit codes {m['exit_codes']}")
        if len(m["digests_after"]) > 1:
            out.append(f"{tag}: runs ended with different digests {m['digests_after']}")
        if not all(m["digest_full_check"]):
            out.append(f"{tag}: digest_full_check false in some run")
        if len(set(m["mean_delta_bytes_per_run"])) > 1:
            out.append(f"{tag}: mean delta size differs between runs: {m['mean_delta_bytes_per_run']}")
        if any(d != a for d, a in zip(m["deltas"], m["active_poses"])):
            out.append(f"{tag}: deltas {m['deltas']} differ from active poses {m['active_poses']}")
    m = res.get("beside_busy")
    if m:
        codes = [x["exit_code"] for x in m["neighbours"]]
        if any(codes) or any(m["exit_codes"]):
            out.append(f"beside_busy: lacero-sim exit codes {m['exit_codes']}, the busy session's {codes}")
        if not all(x["outlasted"] for x in m["neighbours"]):
            out.append("beside_busy: in some round the busy session ended before the replay beside it, so part of "
                       "that replay ran alone")
    cases = res.get("breakdown", {}).get("cases", [])
    if len(cases) == 2 and cases[0]["server_pose_ms"]["p50_ms"] > 0:
        b2b, paced = cases
        f_s = paced["server_pose_ms"]["p50_ms"] / b2b["server_pose_ms"]["p50_ms"]
        f_c = paced["client_delta_ms"]["p50_ms"] / max(b2b["client_delta_ms"]["p50_ms"], 1e-9)
        out.append(f"in-process, no network: the same per-pose work is {f_s:.1f}x (server) and {f_c:.1f}x (client) "
                   f"slower at p50 when paced at {paced['paced_hz']:g} Hz than back to back (caches and CPU cold "
                   "after each 11 ms sleep); compare server_ms above with the paced figure")
    if res.get("breakdown", {}).get("error"):
        out.append(f"breakdown failed: {res['breakdown']['error']}")
    g = res.get("git", {})
    changed = [c for c in g.get("changed", []) if c != "bench/e2e.py"]
    if changed:
        out.append(f"working tree at {g.get('head')} had uncommitted changes during this run: {changed}")
    out.append("server_ms is the server's own figure (zenoh pose callback -> just before the delta is built); it "
               "leaves out building and encoding the Delta and the put")
    return out


def run_bench(args) -> int:
    t_start = time.perf_counter()
    mach = common.machine()
    common.print_machine(mach)
    common.flush()
    res: dict = {"bench": "e2e", "machine": mach, "percentiles": "nearest-rank",
                 "transport": "zenoh peer to peer over tcp on 127.0.0.1, no router; one process per party",
                 "git": git_state()}

    bunny_path = common.MODELS / f"{BUNNY}.obj"
    have_bunny = bunny_path.is_file()
    if not have_bunny:
        why = (f"{common.MODELS} not found" if not common.MODELS.is_dir() else f"{bunny_path} not found")
        print(f"skipped: {BUNNY} ({why})")
        res["skipped"] = {BUNNY: why}
    else:
        res["skipped"] = {}

    server_ep = f"tcp/127.0.0.1:{free_port()}"
    echo_ep = f"tcp/127.0.0.1:{free_port()}"
    res["endpoints"] = {"server": server_ep, "echo": echo_ep}
    procs = Procs()
    tmp = tempfile.TemporaryDirectory(prefix="lacero-e2e-")
    tmpd = Path(tmp.name)
    try:
        # -- start the server and the echo ----------------------------------------------------------------
        server_cmd = [str(_exe("lacero-server")), "serve", "-l", server_ep, "--idle-timeout", "60",
                      "--run-for", str(SERVER_RUN_FOR)]
        if have_bunny:
            server_cmd += ["--mesh-root", str(common.MODELS)]
        server_log = tmpd / "server.log"
        server = procs.start("server", server_cmd, server_log)
        echo_log = tmpd / "echo.log"
        echo = procs.start("echo", [sys.executable, str(Path(__file__).resolve()), "--role", "echo",
                                    "--endpoint", echo_ep, "--run-for", str(CHILD_RUN_FOR)], echo_log)
        res["server_ready_s"] = round(wait_for_line(server, server_log, "ready:", 60.0), 2)
        wait_for_line(echo, echo_log, "ready", 30.0)
        print(f"server on {server_ep} ready in {res['server_ready_s']} s; echo on {echo_ep}", flush=True)

        gesture_bunny = None
        if have_bunny:
            gesture_bunny = tmpd / "bunny_back.jsonl"
            gesture_bunny.write_text("\n".join(bunny_gesture_lines()) + "\n")
            from lacero_protocol.gesture import load
            g = load(gesture_bunny)  # the project's own reader must accept it
            res["bunny_gesture"] = {"samples": len(g.samples), "active": sum(s.active for s in g.samples),
                                    "blade_length": BUNNY_BLADE, "tip_y": BUNNY_TIP_Y,
                                    "z": [BUNNY_Z0, BUNNY_Z1], "step_m": BUNNY_STEP,
                                    "path": "x = -0.2 + 0.02 sin(20 z)", "q": IDENTITY_Q}

        # -- 1. join + snapshot bytes ----------------------------------------------------------------------
        # session ids: e2e-<tag>-<one char>, so the probe and every replay have ids of equal length
        tags = {"slab": None}
        blades = {"slab": 0.02}
        if have_bunny:
            tags[BUNNY] = str(bunny_path)
            blades[BUNNY] = BUNNY_BLADE
        long_blade = _long_blade()
        blades["slab"] = long_blade
        probe_ids = {f"e2e-{t}-p": m for t, m in tags.items()}
        probe = probe_join_snapshot(server_ep, probe_ids, {f"e2e-{t}-p": blades[t] for t in tags})
        res["join_snapshot"] = {t: probe[f"e2e-{t}-p"] for t in tags}
        for t, p in res["join_snapshot"].items():
            print(f"join + snapshot {t}: {p['join_snapshot_bytes']} B ({p['vertices']} vertices, {p['faces']} faces)",
                  flush=True)

        # -- 2. typical delta size -------------------------------------------------------------------------
        first = run_replay(server_ep, "long", "e2e-slab-0", None)
        js_slab = res["join_snapshot"]["slab"]["join_snapshot_bytes"]
        if not first["deltas"]:
            raise RuntimeError(f"the sizing replay applied no deltas: {first}")
        typical = int(round((first["bytes_down"] - js_slab) / first["deltas"]))
        res["typical_delta_bytes"] = typical
        res["sizing_replay"] = {k: first[k] for k in ("deltas", "bytes_down", "latency_ms", "mismatches", "missing")}
        print(f"typical delta (long, default tissue): ({first['bytes_down']} - {js_slab}) B / {first['deltas']} "
              f"= {typical} B", flush=True)

        # -- 3. rounds -------------------------------------------------------------------------------------
        reps = max(1, args.reps)
        per_round = math.ceil(args.rtt_samples / reps)
        rtt, wake, lost, stale, handshakes = [], [], 0, 0, []
        reports = {t: [] for t in tags}
        beside, neighbours = [], []
        gesture_busy = tmpd / "long_x6.jsonl"
        neighbour_gesture(gesture_busy)
        for r in range(1, reps + 1):
            pr = run_ping(echo_ep, typical, per_round, args.rtt_warmup)
            rtt += pr["rtt_ms"]
            wake += pr["wake_ms"]
            lost += pr["lost"]
            stale += pr["stale"]
            handshakes.append(pr["handshake_s"])
            line = [f"round {r}: rtt p50 {common.nearest_rank(pr['rtt_ms'], 50):.3f} ms (n={len(pr['rtt_ms'])})"]
            for t in tags:
                gesture = "long" if t == "slab" else str(gesture_bunny)
                rep = run_replay(server_ep, gesture, f"e2e-{t}-{r % 10}", tags[t])
                reports[t].append(rep)
                line.append(f"{t} p50 {rep['latency_ms']['p50']:.3f} p99 {rep['latency_ms']['p99']:.3f} ms "
                            f"({rep['deltas']} deltas)")
            rep, nb = run_beside_busy(server_ep, gesture_busy, r)
            beside.append(rep)
            neighbours.append(nb)
            lasted = "outlasted it" if nb["outlasted"] else "ENDED FIRST"
            line.append(f"slab beside a busy session p50 {rep['latency_ms']['p50']:.3f} ms "
                        f"(the neighbour: {nb['deltas']} deltas, {lasted})")
            print("; ".join(line), flush=True)

        res["raw_zenoh"] = {"payload_bytes": typical, "rate_hz": RATE_HZ, "warmup_per_round": args.rtt_warmup,
                            "rounds": reps, **common.summary(rtt), "wake": common.summary(wake), "lost": lost,
                            "stale": stale, "handshake_s": handshakes,
                            "measured": "put -> pong subscriber callback (perf_counter), concatenated over rounds"}
        res["ratios"] = {}
        for t in tags:
            m = combine(reports[t], res["join_snapshot"][t]["join_snapshot_bytes"])
            m["reports"] = reports[t]
            res[t] = m
            res["ratios"][t] = {"p50": round(m["latency_ms"]["p50"] / res["raw_zenoh"]["p50_ms"], 3),
                                "p99": round(m["latency_ms"]["p99"] / res["raw_zenoh"]["p99_ms"], 3)}
        m = combine(beside, res["join_snapshot"]["slab"]["join_snapshot_bytes"])
        m["reports"], m["neighbours"] = beside, neighbours
        res["beside_busy"] = m
        alone = res["slab"]["latency_ms"]
        res["ratios"]["beside_busy"] = {"p50": round(m["latency_ms"]["p50"] / alone["p50"], 3),
                                        "p99": round(m["latency_ms"]["p99"] / alone["p99"], 3)}
    finally:
        codes = procs.stop_all()
        res["child_exit_codes"] = codes
        logs = {}
        for name in ("server", "echo"):
            p = tmpd / f"{name}.log"
            if p.exists():
                logs[name] = p.read_text(errors="replace")
        tmp.cleanup()
    if not args.no_breakdown:
        # after the network runs, with the children gone: where a pose's time goes, without zenoh
        try:
            from lacero_server.tear.warmup import warm_up

            warm_up()
            res["breakdown"] = {"cases": [breakdown(None), breakdown(RATE_HZ)]}
        except Exception as exc:  # informative only; never fail the bench for it
            res["breakdown"] = {"error": f"{type(exc).__name__}: {exc}"}
            print(f"breakdown skipped: {res['breakdown']['error']}")
    warn = [ln for ln in logs.get("server", "").splitlines() if " WARNING " in ln or " ERROR " in ln
            or "Traceback" in ln]
    res["server_log_warnings"] = warn[:20]

    rows, checks = build_table(res)
    res["checks"] = checks
    res["notes"] = notes(res)
    if warn:
        res["notes"].append(f"server log has {len(warn)} warning/error line(s), first: {warn[0]}")
    res["all_targets_met"] = all(c["result"] == "PASS" for c in checks.values()) if checks else None
    res["bench_seconds"] = round(time.perf_counter() - t_start, 1)

    return common.finish("e2e", res, rows)


def _long_blade() -> float:
    from lacero_sim.gestures import load

    return load("long").tool.blade_length


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=3, help="rounds: replays per mesh (default 3)")
    ap.add_argument("--rtt-samples", type=int, default=330,
                    help="raw round trips timed in all, split over the rounds (default 330)")
    ap.add_argument("--rtt-warmup", type=int, default=20, help="untimed round trips per round (default 20)")
    ap.add_argument("--no-breakdown", action="store_true",
                    help="skip the in-process (no network) breakdown of a pose's server and client work")
    # child roles (this script starts itself as the echo and the pinger)
    ap.add_argument("--role", choices=("bench", "echo", "ping"), default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, default=1024, help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, default=300, help=argparse.SUPPRESS)
    ap.add_argument("--warmup", type=int, default=20, help=argparse.SUPPRESS)
    ap.add_argument("--run-for", type=float, default=CHILD_RUN_FOR, help=argparse.SUPPRESS)
    ap.add_argument("--handshake-timeout", type=float, default=15.0, help=argparse.SUPPRESS)
    ap.add_argument("--pong-timeout", type=float, default=1.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "echo":
        return role_echo(args)
    if args.role == "ping":
        return role_ping(args)
    return run_bench(args)


if __name__ == "__main__":
    sys.exit(main())
