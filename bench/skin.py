#!/usr/bin/env python
"""Skinning benchmark: posing CesiumMan.glb (3273 vertices, 19 joints, 57 channels) once per 90 Hz frame.

Two figures, each the median and p99 of 900 frames (10 s of the walk) after a warm-up:

- the blend alone (``skin_kernel``: linear blend skinning of the rest mesh by the frame's joint matrices),
  target <= 0.05 ms, against the same blend as one numpy ``einsum`` timed in the same run (the peer);
- a whole frame: clip sampling of all 57 channels, the node hierarchy, the joint matrices and the blend,
  target <= 0.3 ms.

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

TARGETS = {"blend_median_ms": 0.05, "frame_median_ms": 0.3}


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
    for key, target in TARGETS.items():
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
    res["bench_seconds"] = round(time.perf_counter() - t_start, 1)
    return common.finish("skin", res, rows)


if __name__ == "__main__":
    sys.exit(main())
