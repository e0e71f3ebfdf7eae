"""The two demos a newcomer runs first: ``lacero-server demo`` (offline) and ``lacero-sim demo`` (``make demo``:
a real server process, two simulated headsets over Zenoh on loopback). Each must finish, say what it did, and
write the files it names."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh

from lacero_server.cli import main as server_main
from lacero_server.demo import demo_gesture
from lacero_server.mesh.default_tissue import slab
from meshcheck import sliver_count

VENV_BIN = Path(sys.executable).parent


def test_offline_demo(tmp_path, capsys):
    assert server_main(["demo", "--out-dir", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    report = json.loads((tmp_path / "offline_report.json").read_text())
    torn = trimesh.load(tmp_path / "offline_torn.obj", process=False)
    pos, faces = slab()
    assert report["faces_in"] == len(faces) and report["defects"] == 0
    assert len(torn.faces) == report["faces_out"] > len(faces)
    assert sliver_count(torn.vertices, torn.faces) == 0
    assert (tmp_path / "offline_gesture.jsonl").is_file()
    assert f"{report['steps']} steps" in text and "at 18 cm/s sampled at 90 Hz" in text and "(s)" not in text


def test_the_demo_gesture_moves_at_the_speed_it_says():
    g = demo_gesture()
    p = np.array([s.p for s in g.samples if s.active])
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert np.allclose(steps, 0.002, rtol=0.01)  # 18 cm/s at 90 Hz, along the curve


def test_networked_demo(tmp_path):
    """``lacero-sim demo`` starts ``lacero-server serve``, waits for it (a first start compiles the kernels),
    replays the curved incision and a grab, and stops the server."""
    proc = subprocess.run([str(VENV_BIN / "lacero-sim"), "demo", "--out-dir", str(tmp_path)], capture_output=True,
                          text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = proc.stdout
    assert "0 mismatches, 0 missing, 0 resyncs" in out
    assert "came to rest exactly where it was" in out
    report = json.loads((tmp_path / "demo_report.json").read_text())
    assert report["deltas"] == report["active_poses"] > 0 and report["soft_body"]["mismatches"] == 0
    mirror = trimesh.load(tmp_path / "demo_torn.obj", process=False)
    assert len(mirror.faces) == report["soft_body"]["faces"]
    assert "ready:" in (tmp_path / "demo_server.log").read_text()
