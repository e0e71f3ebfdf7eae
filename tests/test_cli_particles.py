"""``lacero-server particles``: decompose a mesh file into soft-body particles, time it, and write the result.

Most cases call ``lacero_server.cli.main`` in-process; one runs the real console script to check that the
last line of standard output is the JSON summary with nothing after it. Bad input gives exit code 2 and one
line on stderr naming what is wrong, and writes nothing.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from lacero_server.cli import main
from lacero_server.mesh.default_tissue import slab
from lacero_server.softbody.reference import decompose_reference
from meshcheck import shared_model


@pytest.fixture(scope="module")
def slab_obj(tmp_path_factory) -> Path:
    pos, faces = slab()
    path = tmp_path_factory.mktemp("mesh") / "slab.obj"
    trimesh.Trimesh(pos, faces, process=False).export(str(path))
    return path


def last_json(out: str) -> dict:
    lines = out.rstrip("\n").split("\n")
    return json.loads(lines[-1])


def test_json_summary_and_the_decomposition_written_for_inspection(capsys, tmp_path, slab_obj):
    out = tmp_path / "particles.json"
    assert main(["particles", str(slab_obj), "--d", "0.01", "--json", "--out", str(out)]) == 0
    summary = last_json(capsys.readouterr().out)
    pos, _ = slab()
    seeds, members, centroids = decompose_reference(pos, np.ones(len(pos), bool), 0.01)
    assert summary["vertices"] == len(pos) and summary["particles"] == len(seeds)
    assert summary["ms"] > 0 and summary["ms_min"] <= summary["ms"] and summary["d"] == 0.01
    assert summary["members_min"] == min(len(m) for m in members)
    written = json.loads(out.read_text())
    assert written["d"] == 0.01 and len(written["particles"]) == len(seeds)
    for got, seed, m, c in zip(written["particles"], seeds, members, centroids):
        assert got["seed"] == seed and got["members"] == m.tolist()
        assert np.allclose(got["centroid"], c, atol=1e-12)


def test_the_papers_bunny_gives_its_78_particles(capsys):
    mesh = shared_model("bunny_3365.obj")
    assert main(["particles", str(mesh), "--d", "0.1", "--json"]) == 0
    summary = last_json(capsys.readouterr().out)
    assert summary["vertices"] == 3365 and summary["particles"] == 78


def test_plain_output_is_for_a_person(capsys, slab_obj):
    assert main(["particles", str(slab_obj), "--d", "0.02"]) == 0
    out = capsys.readouterr().out
    assert "vertices ->" in out and "particles at d = 0.02" in out and "median" in out


@pytest.mark.parametrize("args,needle", [
    (["particles", "nope.obj", "--d", "0.1"], "nope.obj"),
    (["particles", "{mesh}", "--d", "0"], "--d"),
    (["particles", "{mesh}", "--d", "abc"], "--d"),
    (["particles", "{mesh}", "--d", "nan"], "--d"),
    (["particles", "{mesh}", "--d", "0.1", "--repeat", "2"], "--repeat"),
    (["particles", "{mesh}", "--d", "0.1", "--out", "{tmp}/no/such/folder/p.json"], "--out"),
    (["particles", "{mesh}"], "--d"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path, slab_obj, args, needle):
    argv = [a.format(mesh=slab_obj, tmp=tmp_path) for a in args]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse refuses a flag before the command runs
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err
    assert not list(tmp_path.rglob("*.json"))


def test_console_script_last_line_is_the_json(slab_obj):
    exe = Path(sys.executable).with_name("lacero-server")
    run = subprocess.run([str(exe), "particles", str(slab_obj), "--d", "0.015", "--json"], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.endswith("}\n")
    summary = last_json(run.stdout)
    assert {"vertices", "particles", "ms"} <= set(summary)
