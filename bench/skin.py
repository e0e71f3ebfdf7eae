#!/usr/bin/env python
"""Skinning benchmark: posing CesiumMan.glb (3273 vertices, 19 joints, 57 channels) once per 90 Hz frame.

Two figures, each the median and p99 of 900 frames (10 s of the walk) after a warm-up:

- the blend alone (``skin_kernel``: linear blend skinning of the rest mesh by the frame's joint matrices),
  target <= 0.05 ms, against the same blend as one numpy ``einsum`` timed in the same run (the peer);
- a whole frame: clip sampling of all 57 channels, the node hierarchy, the joint matrices and the blend,
  target <= 0.3 ms;
- in a session (no network; what the worker does): the tear step of a scalpel pose while the model walks at
  90 Hz, p99 target <= 0.5 ms, against the same tear on the model standing still; and the frames the walk
  streams, average target <= 20 KB, against the same frames as float32.

Usage: python bench/skin.py [--frames N]; writes bench/results/skin.json. Skips, saying why, when the model
is not beside the checkout.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

TARGETS = {"blend_median_ms": 0.05, "frame_median_ms": 0.3, "walking_tear_p99_ms": 0.5,
           "walking_frame_bytes_avg": 20_000}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=900)
    args, _ = ap.parse_known_args(argv)
    t_start = time.perf_counter()
    res = {"bench": "skin", "machine": common.machine(), "notes": []}
    path = common.MODELS / "rigged" / "CesiumMan.glb"
    rows = []
    if not path.is_file():
        res["skipped"] = [f"{path} not found: the shared test models are not beside this checkout"]
        res["bench_seconds"] = round(time.perf_counter() - t_start, 1)
        return common.finish("skin", res, rows)
    from lacero_server.skin.gltf import load_gltf
    from lacero_server.skin.pose import Skeleton, skin_kernel
    from lacero_server.skin.reference import skin_reference

    model = load_gltf(path)
    sk = Skeleton(model)
    clip = model.clips[0]
    out = np.empty_like(model.positions)
    for i in range(50):  # warm-up (numba cache load or compile)
        skin_kernel(model.positions, model.joints, model.weights, sk.pose(0, i / 90.0), out)
    blend, frame, peer = [], [], []
    err = 0.0
    for i in range(args.frames):
        t = (i / 90.0) % clip.duration
        t0 = time.perf_counter()
        mats = sk.pose(0, t)
        skin_kernel(model.positions, model.joints, model.weights, mats, out)
        frame.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        skin_kernel(model.positions, model.joints, model.weights, mats, out)
        blend.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        want = skin_reference(model.positions, model.joints, model.weights, mats)
        peer.append((time.perf_counter() - t0) * 1e3)
        err = max(err, float(np.abs(out - want).max()))
    b, f, p = common.summary(blend), common.summary(frame), common.summary(peer)
    res.update(vertices=len(model.positions), joints=len(model.joint_nodes), channels=len(clip.channels),
               frames=args.frames, blend=b, frame=f, numpy_einsum_blend=p,
               blend_median_ms=round(float(np.median(blend)), 4), frame_median_ms=round(float(np.median(frame)), 4),
               ratio_blend_over_einsum=round(float(np.median(blend) / np.median(peer)), 4),
               max_abs_diff_from_einsum_m=err, targets=TARGETS)
    checks = {}
    for key in ("blend_median_ms", "frame_median_ms"):
        target = TARGETS[key]
        checks[key] = {"value": res[key], "target": target, "result": "PASS" if res[key] <= target else "MISS"}
    res["checks"] = checks
    rows += [
        ("CesiumMan blend per frame, median", f"{res['blend_median_ms']:.4f} ms", "<= 0.05 ms",
         checks["blend_median_ms"]["result"]),
        ("  blend p99", f"{b['p99_ms']:.4f} ms", "-", "info"),
        ("  numpy einsum blend (the peer), median / ratio", f"{np.median(peer):.4f} ms / "
         f"{res['ratio_blend_over_einsum']:.3f}", "-", "info"),
        ("CesiumMan whole frame (57 channels sampled, hierarchy, joints, blend), median",
         f"{res['frame_median_ms']:.4f} ms", "<= 0.3 ms", checks["frame_median_ms"]["result"]),
        ("  whole frame p99", f"{f['p99_ms']:.4f} ms", "-", "info"),
    ]
    res["notes"].append(f"the blend agrees with the einsum peer to {err:.2e} m")
    walking = walking_session(path, res)
    for key, label, unit in (("walking_tear_p99_ms", "tear step while walking p99 (session, 90 Hz)", "ms"),
                             ("walking_frame_bytes_avg", "frames while walking, average", "B")):
        v = walking[key]
        checks[key] = {"value": v, "target": TARGETS[key], "result": "PASS" if v <= TARGETS[key] else "MISS"}
        rows.append((label, f"{v:g} {unit}", f"<= {TARGETS[key]:g} {unit}", checks[key]["result"]))
    rows += [("  tear step while walking p50; standing still p50 / p99",
              f"{walking['walking_tear']['p50_ms']} ms; {walking['still_tear']['p50_ms']} / "
              f"{walking['still_tear']['p99_ms']} ms", "-", "info"),
             ("  whole pose handling while walking p50 / p99 (particle map and skin data included)",
              f"{walking['walking_handle_pose']['p50_ms']} / {walking['walking_handle_pose']['p99_ms']} ms", "-",
              "info"),
             ("  same frames as float32 (the peer), average / ratio",
              f"{walking['float32_frame_bytes_avg']:.0f} B / {walking['ratio_frames_over_float32']:.3f}", "-",
              "info")]
    res["bench_seconds"] = round(time.perf_counter() - t_start, 1)
    return common.finish("skin", res, rows)


def walking_session(path: Path, res: dict) -> dict:
    """A session on the model: tear across its chest while it walks, and while it stands; frame sizes."""
    import math

    from lacero_protocol.messages import Frame, Pose, decode
    from lacero_server.service.session import Session, SessionLimits
    from lacero_server.skin.glbio import load_skinned
    from lacero_server.tear.warmup import warm_up

    warm_up()
    make, skin = load_skinned(path).session_parts()
    q = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))
    out = {}
    for case in ("walking", "still"):
        sent = []
        s = Session(case, make, 0.0, 0.6, sent.append, SessionLimits(), skin=skin)
        s.stop()
        s.join_worker()
        s.admit("c")
        if case == "walking":
            s.animate("play")
        times, server = [], []
        for rep in range(3):  # three 2 mm-step strokes across the chest, the blade 3 cm, its tip 1.7 cm deep
            y = 1.06 + 0.04 * rep
            for i in range(101):
                s._tick()
                p = Pose("c", 1000 * rep + i, 0.0, "scalpel", (-0.1 + 0.002 * i, y, 0.06), q, True)
                before = len(sent)
                t0 = time.perf_counter()
                s.handle_pose(p, t0)
                s._finish_tear()  # the particle-map and skin updates for the tear (the worker runs them next)
                times.append((time.perf_counter() - t0) * 1e3)
                delta = decode(sent[before], max_bytes=1 << 30) if len(sent) > before else None
                if delta is not None and delta.KIND == "delta" and i > 0:
                    server.append(delta.server_us / 1e3)
            s.handle_pose(Pose("c", 1000 * rep + 999, 0.0, "scalpel", (0.1, y, 0.2), q, False))
        out[f"{case}_handle_pose"] = common.summary(times)
        out[f"{case}_tear"] = common.summary(server)
        out[f"{case}_torn"] = bool(s.torn)
        frames = [decode(b, max_bytes=1 << 30) for b in sent]
        sizes = [len(b) for b, f in zip(sent, frames, strict=True) if isinstance(f, Frame) and len(f.exact_ids) == 0]
        f32 = [len(f.slots()) * 16 + 200 for f in frames if isinstance(f, Frame) and len(f.exact_ids) == 0]
        if case == "walking":
            out["walking_frame_bytes_avg"] = round(float(np.mean(sizes)), 1)
            out["float32_frame_bytes_avg"] = round(float(np.mean(f32)), 1)
            out["ratio_frames_over_float32"] = round(float(np.mean(sizes) / np.mean(f32)), 4)
            out["frames"] = len(sizes)
    out["walking_tear_p99_ms"] = out["walking_tear"]["p99_ms"]
    res["walking"] = out
    res["notes"].append("session: a tear step is a pose's arrival to its delta's publication (blade, grid rebuild when "
                        "the walk moved the tissue, tear, digest, delta), as the delta's server_us reports it; the "
                        "particle-map and skin updates that follow the publication (the worker runs them once the "
                        "delta had 1 ms to travel) are in handle_pose's figures; "
                        "the float32 peer is 16 B per moved vertex plus the same 200 B envelope")
    return out


if __name__ == "__main__":
    sys.exit(main())
