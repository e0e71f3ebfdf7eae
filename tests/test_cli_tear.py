"""Tests of ``lacero-server tear``: the offline tear of a mesh file along a recorded gesture.

Most cases call ``lacero_server.cli.main`` in-process (a subprocess pays seconds of import and numba cache
load); two tests run the real console script.

Bad input must give exit code 2, exactly one line on stderr naming the file (``path:LINE:`` for gesture
problems) and what is wrong, and leave nothing behind: no OUT, no REPORT, no ``.<name>.*`` temp file.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from lacero_server.cli import main
from lacero_server.mesh.default_tissue import slab
from lacero_server.offline import nearest_rank
from lacero_server.tolerances import Tolerances

# -- the gesture used throughout --------------------------------------------------------------------------

#: R(q) turns the blade's +y into +z: with the tip at z = -4 mm and L = 2 cm it stands upright through the top
UPRIGHT = [math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)]
BLADE = 0.02
#: the stroke runs along x at this y: between the slab's grid lines (y = +-1.48 mm), so no input vertex is
#: near the cut plane y = Y0
Y0 = 0.0005
N_SAMPLES = 31  # x from -0.03 to 0.03 in 2 mm steps
GAP = 15  # the sample (x = 0) that is inactive: it splits the stroke in two
HEADER = {"format": "lacero-gesture", "version": 1, "tool": {"kind": "scalpel", "blade_length": BLADE}}

REPORT_KEYS = {"steps", "step_ms", "p50_ms", "p99_ms", "max_ms", "cold_start_ms", "vertices_in", "faces_in",
               "vertices_out", "faces_out", "width"}


def sample(i: int, q=UPRIGHT, **extra) -> dict:
    s = {"t": i / 90, "p": [-0.03 + 0.002 * i, Y0, -0.004], "q": list(q), "active": i != GAP}
    s.update(extra)
    return s


def stroke(q=UPRIGHT, **extra) -> list[dict]:
    return [sample(i, q, **extra) for i in range(N_SAMPLES)]


def write_gesture(path: Path, lines) -> Path:
    """Write JSON Lines; each item is a dict (dumped) or a str (written verbatim)."""
    text = "".join((x if isinstance(x, str) else json.dumps(x)) + "\n" for x in lines)
    path.write_text(text, encoding="utf-8")
    return path


def expected_steps(samples: list[dict]) -> int:
    """Steps the report must time: pairs of consecutive samples that are both active."""
    active = [s.get("active", True) for s in samples]
    return sum(a and b for a, b in zip(active, active[1:]))


# -- fixtures and helpers ---------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def slab_arrays():
    return slab()


@pytest.fixture(scope="session")
def slab_obj(tmp_path_factory, slab_arrays) -> Path:
    pos, faces = slab_arrays
    path = tmp_path_factory.mktemp("mesh") / "slab.obj"
    trimesh.Trimesh(pos, faces, process=False).export(str(path))
    return path


@pytest.fixture
def good_gesture(tmp_path) -> Path:
    return write_gesture(tmp_path / "gesture.jsonl", [HEADER, *stroke()])


@pytest.fixture
def outdir(tmp_path) -> Path:
    """An empty folder that receives OUT and REPORT; for bad input it must still be empty afterwards."""
    d = tmp_path / "result"
    d.mkdir()
    return d


def call(argv) -> int:
    """main(argv), with argparse's SystemExit turned into its exit code."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code


def tear(mesh, gesture, out, report=None, width=0.0, opening=None) -> int:
    argv = ["tear", mesh, gesture, "--width", repr(float(width)), "--out", out]
    if report is not None:
        argv += ["--report", report]
    if opening is not None:
        argv += ["--open", repr(float(opening))]
    return call(argv)


def assert_bad(capsys, argv, outdir: Path, *needles: str) -> str:
    """Run a bad command; check exit 2, one stderr line holding every needle, nothing written."""
    out, report = outdir / "torn.obj", outdir / "report.json"
    capsys.readouterr()
    code = call([*argv, "--out", out, "--report", report])
    cap = capsys.readouterr()
    lines = cap.err.splitlines()
    assert code == 2, (code, cap.err)
    assert len(lines) == 1, cap.err
    line = lines[0]
    for needle in needles:
        assert needle in line, (needle, line)
    assert "Traceback" not in cap.err
    assert not out.exists() and not report.exists()
    assert sorted(p.name for p in outdir.iterdir()) == []  # no partial file, no stray .torn.obj.* temp file
    return line


def load_out(path: Path) -> trimesh.Trimesh:
    m = trimesh.load(str(path), process=False, force="mesh")
    assert isinstance(m, trimesh.Trimesh)
    return m


def boundary_edge_count(faces: np.ndarray) -> int:
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    return int((count == 1).sum())


# -- 1. unreadable, missing and empty meshes --------------------------------------------------------------

def _random_obj(path: Path):
    path.write_bytes(np.random.default_rng(1234).bytes(4096))


def _garbage_ply(path: Path):
    path.write_bytes(b"ply\n" + np.random.default_rng(99).bytes(512))


def _truncated_ply(path: Path):
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
                     b"property float y\nproperty float z\nelement face 50\n"
                     b"property list uchar int vertex_indices\nend_header\n"
                     + np.random.default_rng(7).bytes(64))


def _text_obj(path: Path):
    path.write_text("hello, this is not a mesh\n")


def _empty_obj(path: Path):
    path.write_bytes(b"")


def _flat_obj(path: Path):
    path.write_text("v 0 0\nv 0.04 0\nv 0 0.04\nf 1 2 3\n")  # two coordinates per vertex


def _ply_face_out_of_range(path: Path):
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n0.04 0 0\n0 0.04 0\n3 0 1 7\n")


def _off_cut_mid_line(path: Path):
    # every line is there, but the last face was cut off after its second index
    path.write_text("OFF\n4 2 0\n0 0 0\n0.04 0 0\n0 0.04 0\n0.04 0.04 0\n3 0 1 3\n3 0 3\n")


def _obj_face_out_of_range(path: Path):
    path.write_text("v 0 0 0\nv 0.04 0 0\nv 0 0.04 0\nf 1 2 4\n")


def _cut_off_off(path: Path):
    # the header counts two faces, the file ends after one (trimesh would read the one)
    path.write_text("OFF\n4 2 0\n0 0 0\n0.04 0 0\n0 0.04 0\n0.04 0.04 0\n3 0 1 3\n")


def _tiny_obj(path: Path):
    # squared edge lengths underflow to 0: the tear's tolerances and angle tests would be meaningless
    path.write_text("v 0 0 0\nv 1e-200 0 0\nv 0 1e-200 0\nv 1e-200 1e-200 0\nf 1 2 4\nf 1 4 3\n")


@pytest.mark.parametrize("name, make", [
    ("flat.obj", _flat_obj),
    ("index.ply", _ply_face_out_of_range),
    ("tiny.obj", _tiny_obj),
    ("cut.off", _cut_off_off),
    ("index.obj", _obj_face_out_of_range),
    ("cut_line.off", _off_cut_mid_line),
    ("random.obj", _random_obj),
    ("garbage.ply", _garbage_ply),
    ("truncated.ply", _truncated_ply),
    ("text.obj", _text_obj),
    ("empty.obj", _empty_obj),
    ("missing.obj", None),
])
def test_bad_mesh(capsys, tmp_path, outdir, good_gesture, name, make):
    mesh = tmp_path / name
    if make is not None:
        make(mesh)
    line = assert_bad(capsys, ["tear", mesh, good_gesture], outdir, str(mesh))
    assert "mesh" in line
    if make is None:
        assert "no such" in line
    assert mesh.exists() == (make is not None)  # the input is not touched


def test_a_device_or_folder_as_the_mesh(capsys, tmp_path, outdir, good_gesture):
    for mesh in ("/dev/null", tmp_path):
        line = assert_bad(capsys, ["tear", mesh, good_gesture], outdir, str(mesh))
        assert "not a mesh file" in line, line


def test_missing_gesture_file(capsys, tmp_path, outdir, slab_obj):
    gesture = tmp_path / "nope.jsonl"
    line = assert_bad(capsys, ["tear", slab_obj, gesture], outdir, str(gesture))
    assert "cannot read" in line


# -- 2-6, 8. malformed gestures ----------------------------------------------------------------------------

def test_gesture_line_not_json(capsys, tmp_path, outdir, slab_obj):
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, sample(0), '{"t": 0.1, "p": [0, 0', sample(2)])
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:3:", "gesture.jsonl:3")
    assert "JSON" in line


NON_FINITE = {"NaN": "NaN", "Infinity": "Infinity", "-Infinity": "-Infinity", "1e999": "1e999"}


@pytest.mark.parametrize("token", list(NON_FINITE))
@pytest.mark.parametrize("field", ["t", "p", "q"])
def test_gesture_non_finite_number(capsys, tmp_path, outdir, slab_obj, token, field):
    s = sample(2)
    placeholder = 123456.0  # replaced by the bare token in the text
    if field == "t":
        s["t"] = placeholder
    else:
        s[field][1] = placeholder
    bad = json.dumps(s).replace("123456.0", NON_FINITE[token])
    assert NON_FINITE[token] in bad
    # the tokens NaN / Infinity are what Python's json.dumps writes for float('nan') / float('inf')
    if token == "NaN":
        assert json.dumps(float("nan")) == "NaN"
    lines = [HEADER, sample(0), sample(1), bad, sample(4)]
    g = write_gesture(tmp_path / "gesture.jsonl", lines)
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:4:")
    assert "nan" in line.lower() or "inf" in line.lower()


def test_gesture_nan_written_by_json_dumps(capsys, tmp_path, outdir, slab_obj):
    s = sample(1)
    s["p"][0] = float("nan")
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, sample(0), s])
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:3:")
    assert "NaN" in line


def test_gesture_zero_quaternion(capsys, tmp_path, outdir, slab_obj):
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, sample(0), sample(1), sample(2, q=[0, 0, 0, 0])])
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:4:")
    assert "zero quaternion" in line


def test_gesture_time_goes_backwards(capsys, tmp_path, outdir, slab_obj):
    s3 = sample(3)
    s3["t"] = sample(1)["t"]  # after sample(2): backwards
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, sample(0), sample(1), sample(2), s3])
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:5:")
    assert "backwards" in line


def test_gesture_equal_times_are_fine(tmp_path, outdir, slab_obj):
    samples = stroke()
    samples[5]["t"] = samples[4]["t"]  # time may stand still, it just must not go back
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, *samples])
    assert tear(slab_obj, g, outdir / "torn.obj") == 0


@pytest.mark.parametrize("blade", [0, 0.0, -1, "0.02", None, True, "missing"])
def test_gesture_blade_length_not_positive(capsys, tmp_path, outdir, slab_obj, blade):
    header = json.loads(json.dumps(HEADER))
    if blade == "missing":
        del header["tool"]["blade_length"]
    else:
        header["tool"]["blade_length"] = blade
    g = write_gesture(tmp_path / "gesture.jsonl", [header, *stroke()])
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:1:")
    assert "blade_length" in line


def _header_with(**kw):
    h = json.loads(json.dumps(HEADER))
    h.update(kw)
    return h


@pytest.mark.parametrize("first, needle", [
    (_header_with(format="lacero-gestures"), "format"),
    (_header_with(format=None), "format"),
    (_header_with(version=2), "version"),
    (_header_with(version="1"), "version"),
    (_header_with(version=0), "version"),
    ({k: v for k, v in HEADER.items() if k != "version"}, "version"),
    (sample(0), "format"),  # no header: the first line is a sample
    ([1, 2, 3], "header"),
])
def test_gesture_bad_header(capsys, tmp_path, outdir, slab_obj, first, needle):
    g = write_gesture(tmp_path / "gesture.jsonl", [first, *stroke()])
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:1:")
    assert needle in line


@pytest.mark.parametrize("text", ["", "\n\n  \n"])
def test_gesture_empty_file(capsys, tmp_path, outdir, slab_obj, text):
    g = tmp_path / "gesture.jsonl"
    g.write_text(text)
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:1:")
    assert "empty" in line


def test_gesture_header_only_tears_nothing(tmp_path, outdir, slab_obj, slab_arrays):
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER])
    report = outdir / "report.json"
    assert tear(slab_obj, g, outdir / "torn.obj", report) == 0
    r = json.loads(report.read_text())
    assert r["steps"] == 0 and r["step_ms"] == [] and r["faces_out"] == len(slab_arrays[1])


def test_the_header_tool_is_only_the_samples_default(tmp_path, outdir, slab_obj, slab_arrays):
    """PROTOCOL.md: the header's kind is the default tool of the samples; samples that name the scalpel tear."""
    header = {**HEADER, "tool": {"kind": "probe", "blade_length": BLADE, "radius": 0.004}}
    g = write_gesture(tmp_path / "gesture.jsonl", [header, *stroke(tool="scalpel")])
    report = outdir / "report.json"
    assert tear(slab_obj, g, outdir / "torn.obj", report) == 0
    r = json.loads(report.read_text())
    assert r["steps"] == expected_steps(stroke()) and r["faces_out"] > len(slab_arrays[1])


def test_a_gesture_without_scalpel_samples_is_refused(capsys, tmp_path, outdir, slab_obj):
    header = {**HEADER, "tool": {"kind": "probe", "radius": 0.004}}
    g = write_gesture(tmp_path / "gesture.jsonl", [header, *stroke()])
    assert_bad(capsys, ["tear", slab_obj, g], outdir, str(g), "needs scalpel samples", "probe")


def test_open_with_a_width_is_refused(capsys, outdir, slab_obj, good_gesture):
    # a tear with a width has a gap, not lips: --open would do nothing, and the report would say it had
    assert_bad(capsys, ["tear", slab_obj, good_gesture, "--width", "0.002", "--open", "0.001"], outdir,
               "--open", "--width")


def test_gesture_version_true_is_rejected(capsys, tmp_path, outdir, slab_obj):
    g = write_gesture(tmp_path / "gesture.jsonl", [_header_with(version=True), *stroke()])
    assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:1:", "version")


HUGE_INT = "1" + "0" * 400  # a valid JSON number; Python parses it as an int too large for a float


@pytest.mark.parametrize("where", ["p", "t", "blade_length"])
def test_gesture_huge_integer(capsys, tmp_path, outdir, slab_obj, where):
    placeholder = 123456.0  # replaced by the huge integer in the text
    header, s = json.loads(json.dumps(HEADER)), sample(3)
    if where == "blade_length":
        header["tool"]["blade_length"] = placeholder
        bad_line = 1
    elif where == "t":
        s["t"] = placeholder
        bad_line = 5
    else:
        s["p"][0] = placeholder
        bad_line = 5
    lines = [json.dumps(header).replace("123456.0", HUGE_INT), sample(0), sample(1), sample(2),
             json.dumps(s).replace("123456.0", HUGE_INT)]
    g = write_gesture(tmp_path / "gesture.jsonl", lines)
    assert HUGE_INT in g.read_text()
    try:
        assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:{bad_line}:")
    except OverflowError:
        pytest.fail("OverflowError escaped from the gesture reader")


@pytest.mark.parametrize("extra, needle", [
    ("[" * 5000 + "]" * 5000, "nested"),  # deeper than Python's JSON decoder recurses
    ("1" * 5000, "digits"),  # more digits than Python converts to an int
    ("1e400", "infinity"),  # NaN is refused anywhere on a line; so is a number beyond a float
])
def test_gesture_unknown_field_that_json_cannot_hold(capsys, tmp_path, outdir, slab_obj, extra, needle):
    bad = json.dumps(sample(2, note=0)).replace('"note": 0', f'"note": {extra}')
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, sample(0), sample(1), bad, sample(4)])
    line = assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:4:")
    assert needle in line


@pytest.mark.parametrize("separator", ["\u2028", "\u2029", "\u0085"])
def test_unicode_line_breaks_inside_a_string_are_characters(capsys, tmp_path, outdir, slab_obj, separator):
    """JSON allows these raw inside a string, and a JSON Lines line ends at a newline only: the sample with one
    is read, and a bad line after it is reported under its own number."""
    samples = stroke()
    samples[3]["note"] = f"a{separator}b"

    def lines():
        return [HEADER, *samples[:3], json.dumps(samples[3], ensure_ascii=False), *samples[4:]]

    g = write_gesture(tmp_path / "gesture.jsonl", lines())
    assert separator in g.read_text(encoding="utf-8")
    assert tear(slab_obj, g, outdir / "torn.obj") == 0
    samples[6]["t"] = 0.0  # backwards, on line 8
    g = write_gesture(tmp_path / "gesture.jsonl", lines())
    (outdir / "torn.obj").unlink()
    assert_bad(capsys, ["tear", slab_obj, g], outdir, f"{g}:8:", "backwards")


def test_gesture_with_crlf_or_cr_line_ends(tmp_path, outdir, slab_obj):
    text = "".join(json.dumps(x) + "\n" for x in [HEADER, *stroke()])
    for i, end in enumerate(["\r\n", "\r"]):
        g = tmp_path / f"gesture{i}.jsonl"
        g.write_bytes(text.replace("\n", end).encode())
        report = outdir / f"report{i}.json"
        assert tear(slab_obj, g, outdir / f"torn{i}.obj", report) == 0
        assert json.loads(report.read_text())["steps"] == expected_steps(stroke())


def test_gesture_from_a_device_is_refused(capsys, outdir, slab_obj):
    """A device is no gesture file: /dev/zero would be read until memory runs out (this test names /dev/null,
    which ends at once, so that a reader that tries it fails here instead of eating the machine)."""
    line = assert_bad(capsys, ["tear", slab_obj, "/dev/null"], outdir, "/dev/null")
    assert "device" in line


def test_gesture_from_a_pipe_is_read(tmp_path, outdir, slab_obj):
    """A shell's ``<(...)`` hands the command a pipe: it is read to its end."""
    import os
    import threading

    text = "".join(json.dumps(x) + "\n" for x in [HEADER, *stroke()]).encode()
    r, w = os.pipe()

    def feed():
        with os.fdopen(w, "wb") as fh:
            fh.write(text)

    threading.Thread(target=feed).start()
    try:
        report = outdir / "report.json"
        assert tear(slab_obj, f"/dev/fd/{r}", outdir / "torn.obj", report) == 0
    finally:
        os.close(r)
    assert json.loads(report.read_text())["steps"] == expected_steps(stroke())


# -- 7, 9. bad --width / --open ----------------------------------------------------------------------------

@pytest.mark.parametrize("option, value", [
    ("--width", "-1"), ("--width", "nan"), ("--width", "inf"), ("--width", "-inf"), ("--width", "abc"),
    ("--open", "-1"), ("--open", "-0.001"), ("--open", "nan"), ("--open", "inf"),
])
def test_bad_option_value(capsys, outdir, slab_obj, good_gesture, option, value):
    line = assert_bad(capsys, ["tear", slab_obj, good_gesture, f"{option}={value}"], outdir, option)
    assert value in line


@pytest.mark.parametrize("value", ["-1", "-1e-300", "-2E-2", "-.5", "-inf", "-1e3", "-1_0"])
def test_negative_width_as_separate_argument(capsys, outdir, slab_obj, good_gesture, value):
    # "--width -1e-3" (two arguments): the value must be taken as the value, not as an option (argparse reads
    # "-1e-3" as one, and said "expected one argument")
    for option in ("--width", "--open"):
        line = assert_bad(capsys, ["tear", slab_obj, good_gesture, option, value], outdir, option, ">= 0")
        assert repr(value) in line, line


def test_negative_values_are_attached_to_their_flag_only():
    from lacero_protocol.cli_args import attach_negative_values

    assert attach_negative_values(["--width", "-1e-3", "-v", "--json", "--d", "-inf", "--", "-5"]) == \
        ["--width=-1e-3", "-v", "--json", "--d=-inf", "--", "-5"]
    assert attach_negative_values(["--x=1", "-2", "-3", "-4"]) == ["--x=1", "-2", "-3", "-4"]


@pytest.mark.parametrize("name", ["torn.txt", "torn", "torn.gltf"])  # a .gltf would be several files
def test_unsupported_out_suffix(capsys, outdir, slab_obj, good_gesture, name):
    out = outdir / name
    capsys.readouterr()
    assert call(["tear", slab_obj, good_gesture, "--out", out]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and str(out) in err[0] and "format" in err[0]
    assert list(outdir.iterdir()) == []


def test_out_folder_missing(capsys, tmp_path, slab_obj, good_gesture):
    out = tmp_path / "no" / "such" / "torn.obj"
    capsys.readouterr()
    assert call(["tear", slab_obj, good_gesture, "--out", out]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and str(out) in err[0]
    assert not (tmp_path / "no").exists()


@pytest.mark.parametrize("which", ["report", "out"])
def test_output_path_is_a_directory(capsys, tmp_path, slab_obj, good_gesture, which):
    folder = tmp_path / "result"
    folder.mkdir()
    out, report = folder / "torn.obj", folder / "report.json"
    (out if which == "out" else report).mkdir()
    capsys.readouterr()
    try:
        code = call(["tear", slab_obj, good_gesture, "--out", out, "--report", report])
    except IsADirectoryError:
        pytest.fail("IsADirectoryError escaped")
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1
    assert sorted(p.name for p in folder.iterdir()) == [out.name if which == "out" else report.name]


def test_report_and_out_the_same_file(capsys, outdir, slab_obj, good_gesture):
    out = outdir / "torn.obj"
    capsys.readouterr()
    assert call(["tear", slab_obj, good_gesture, "--out", out, "--report", out]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "same file" in err[0]
    assert list(outdir.iterdir()) == []


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc, a folder no file can be made in")
def test_a_report_that_cannot_be_written_leaves_no_mesh(capsys, outdir, slab_obj, good_gesture):
    """The mesh and the report appear together or not at all: a report the folder refuses (/proc takes no new
    file, even from root) leaves no OUT behind, and one line says which file could not be written."""
    report = Path("/proc") / "lacero-report.json"
    capsys.readouterr()
    assert call(["tear", slab_obj, good_gesture, "--out", outdir / "torn.obj", "--report", report]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and str(report) in err[0] and "cannot write" in err[0]
    assert list(outdir.iterdir()) == []


# -- 10. a valid run ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def valid_run(tmp_path_factory, slab_obj):
    d = tmp_path_factory.mktemp("valid")
    samples = stroke()
    g = write_gesture(d / "gesture.jsonl", [HEADER, *samples])
    out, report = d / "torn.obj", d / "report.json"
    assert tear(slab_obj, g, out, report) == 0
    return samples, out, json.loads(report.read_text()), d


def test_valid_run_writes_mesh(valid_run, slab_arrays):
    _, out, report, d = valid_run
    faces = slab_arrays[1]
    m = load_out(out)
    assert len(m.faces) > len(faces)
    assert np.isfinite(m.vertices).all()
    assert len(m.faces) == report["faces_out"]
    assert len(m.vertices) >= report["vertices_out"] > report["vertices_in"]
    assert boundary_edge_count(faces) == 0  # the slab is closed...
    assert boundary_edge_count(np.asarray(m.faces)) > 0  # ...and the width-0 tear opened it
    assert sorted(p.name for p in d.iterdir()) == ["gesture.jsonl", "report.json", "torn.obj"]


def test_valid_run_report(valid_run, slab_arrays):
    samples, _, r, _ = valid_run
    pos, faces = slab_arrays
    assert REPORT_KEYS <= set(r)
    n = expected_steps(samples)
    assert n == 2 * (GAP - 1)  # the inactive sample splits 31 samples into two strokes of 15 samples
    assert r["steps"] == n
    assert isinstance(r["step_ms"], list) and len(r["step_ms"]) == n
    assert all(isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in r["step_ms"])
    for key, pct in (("p50_ms", 50), ("p99_ms", 99), ("max_ms", 100)):
        assert r[key] == pytest.approx(nearest_rank(r["step_ms"], pct), abs=1e-4), key
    # independently of the library's helper: nearest rank = sorted[ceil(p/100 * n) - 1]
    s = sorted(r["step_ms"])
    assert r["p50_ms"] == pytest.approx(s[math.ceil(0.50 * n) - 1], abs=1e-4)
    assert r["p99_ms"] == pytest.approx(s[math.ceil(0.99 * n) - 1], abs=1e-4)
    assert r["max_ms"] == pytest.approx(s[-1], abs=1e-4)
    assert r["cold_start_ms"] >= 0
    assert r["vertices_in"] == len(pos) and r["faces_in"] == len(faces)
    assert r["faces_out"] > r["faces_in"] and r["vertices_out"] > r["vertices_in"]
    assert r["width"] == 0.0
    assert r["defects"] == 0 and r["steps_planned_again"] == 0 and r["steps_adding_slivers"] == 0


def test_valid_run_stroke_without_gap(tmp_path, outdir, slab_obj):
    samples = [dict(s, active=True) for s in stroke()]
    samples.insert(0, dict(samples[0], active=False))  # a lifted sample first, at the same time
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, *samples])
    report = outdir / "report.json"
    assert tear(slab_obj, g, outdir / "torn.obj", report) == 0
    r = json.loads(report.read_text())
    assert r["steps"] == expected_steps(samples) == N_SAMPLES - 1
    assert len(r["step_ms"]) == r["steps"]


def test_valid_run_with_width(tmp_path, outdir, slab_obj, good_gesture):
    report = outdir / "report.json"
    assert tear(slab_obj, good_gesture, outdir / "torn.obj", report, width=0.002) == 0
    r = json.loads(report.read_text())
    assert r["width"] == 0.002
    m = load_out(outdir / "torn.obj")
    assert len(m.faces) == r["faces_out"] and np.isfinite(m.vertices).all()
    # the 2 mm gap is removed: no vertex lies strictly inside the slab |y - Y0| < 1 mm of the cut region
    v = np.asarray(m.vertices)
    inside = (np.abs(v[:, 1] - Y0) < 0.001 - 2e-4) & (v[:, 2] > -0.004 + 2e-4) & \
             (((v[:, 0] > -0.03 + 2e-4) & (v[:, 0] < -0.002 - 2e-4)) | ((v[:, 0] > 0.002 + 2e-4) & (v[:, 0] < 0.03 - 2e-4)))
    assert not inside.any()


def test_no_report_option(tmp_path, outdir, slab_obj, good_gesture):
    assert tear(slab_obj, good_gesture, outdir / "torn.obj") == 0
    assert sorted(p.name for p in outdir.iterdir()) == ["torn.obj"]


def _off_both(out_v, in_v, plane_tol, vertex_tol=1e-6):
    """Mask of output vertices that are neither (close to) an input vertex nor on the cut plane y = Y0."""
    from scipy.spatial import cKDTree
    dist, _ = cKDTree(in_v).query(out_v)
    return (dist > vertex_tol) & (np.abs(out_v[:, 1] - Y0) > plane_tol)


def test_open_moves_the_lips(tmp_path, outdir, slab_obj, good_gesture, slab_arrays):
    in_v = slab_arrays[0]
    # a crossing may be snapped to a nearby vertex or edge, by at most snap_cap (< 0.001 of the extent)
    plane_tol = Tolerances.for_extent(0.12).snap_cap * 1.01
    closed, opened = outdir / "closed.obj", outdir / "opened.obj"
    assert tear(slab_obj, good_gesture, closed, opening=0.0) == 0
    assert tear(slab_obj, good_gesture, opened, opening=0.0004) == 0
    vc = np.asarray(load_out(closed).vertices)
    vo = np.asarray(load_out(opened).vertices)
    # width 0, no opening: every vertex is an input vertex or a new one on the cut plane
    assert not _off_both(vc, in_v, plane_tol).any()
    assert len(vc) > len(in_v)
    # with an opening the lips move off the plane (by up to 0.4 mm; more than plane_tol mid-stroke)
    assert _off_both(vo, in_v, plane_tol).any()
    assert np.isfinite(vo).all()
    # the opening moves vertices, it does not change topology
    assert len(load_out(opened).faces) == len(load_out(closed).faces)


# -- 11, 12. normalised quaternions, ignored fields --------------------------------------------------------

def _run(mesh, tmp_path, name, samples, suffix=".obj", **kw) -> Path:
    g = write_gesture(tmp_path / f"{name}.jsonl", [HEADER, *samples])
    out = tmp_path / f"{name}{suffix}"
    assert tear(mesh, g, out, **kw) == 0
    return out


@pytest.fixture(scope="module")
def unit_out(tmp_path_factory, slab_obj):
    d = tmp_path_factory.mktemp("unit")
    g = write_gesture(d / "unit.jsonl", [HEADER, *stroke()])
    out = d / "unit.obj"
    assert tear(slab_obj, g, out) == 0
    return out


def _same_mesh(a: Path, b: Path):
    ma, mb = load_out(a), load_out(b)
    assert np.array_equal(ma.faces, mb.faces)
    np.testing.assert_allclose(ma.vertices, mb.vertices, rtol=0, atol=1e-9)


@pytest.mark.parametrize("scale", [2.5, 0.001, -1.0, -3.0])
def test_non_unit_quaternion_is_normalised(slab_obj, tmp_path, unit_out, scale):
    q = [scale * c for c in UPRIGHT]
    assert abs(math.sqrt(sum(c * c for c in q)) - 1) > 0.5 or scale < 0
    out = _run(slab_obj, tmp_path, "scaled", stroke(q=q))
    _same_mesh(out, unit_out)


def test_huge_but_valid_quaternion(slab_obj, capsys, tmp_path, outdir, unit_out):
    samples = stroke()
    samples[5]["q"] = [1e200, 0.0, 0.0, 1e200]  # the same rotation as UPRIGHT
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, *samples])
    capsys.readouterr()
    code = tear(slab_obj, g, outdir / "torn.obj")
    err = capsys.readouterr().err.splitlines()
    if code == 2:  # rejecting it with a one-line message is acceptable too
        assert len(err) == 1 and f"{g}:7:" in err[0] and list(outdir.iterdir()) == []
    else:
        assert code == 0
        _same_mesh(outdir / "torn.obj", unit_out)


def test_unknown_sample_fields_are_ignored(slab_obj, tmp_path, unit_out):
    samples = stroke(pressure=0.5, comment="hi", extra={"nested": [1, 2, {"a": None}]}, tool_id=7)
    out = _run(slab_obj, tmp_path, "extra", samples)
    assert out.read_bytes() == unit_out.read_bytes()


def test_explicit_scalpel_tool_per_sample(slab_obj, tmp_path, unit_out):
    out = _run(slab_obj, tmp_path, "tool", stroke(tool="scalpel"))
    assert out.read_bytes() == unit_out.read_bytes()


# -- 13. output formats ------------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".ply", ".stl", ".off", ".OBJ"])
def test_output_format_by_suffix(slab_obj, tmp_path, suffix, slab_arrays):
    report = tmp_path / "report.json"
    out = _run(slab_obj, tmp_path, "torn", stroke(), suffix=suffix, report=report)
    r = json.loads(report.read_text())
    m = load_out(out)
    assert len(m.faces) == r["faces_out"] > len(slab_arrays[1])
    assert np.isfinite(m.vertices).all()
    if suffix == ".ply":
        assert out.read_bytes().startswith(b"ply")
    if suffix == ".off":
        assert out.read_bytes().lstrip().startswith(b"OFF")
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]


# -- 14. determinism ---------------------------------------------------------------------------------------

def test_same_gesture_twice_gives_identical_bytes(slab_obj, tmp_path, unit_out):
    a = _run(slab_obj, tmp_path, "a", stroke(), report=tmp_path / "a.json")
    b = _run(slab_obj, tmp_path, "b", stroke(), report=tmp_path / "b.json")
    assert a.read_bytes() == b.read_bytes() == unit_out.read_bytes()
    ra, rb = (json.loads((tmp_path / n).read_text()) for n in ("a.json", "b.json"))
    timing = {"step_ms", "p50_ms", "p99_ms", "max_ms", "cold_start_ms", "gesture"}
    assert {k: v for k, v in ra.items() if k not in timing} == {k: v for k, v in rb.items() if k not in timing}


# -- the real console script -------------------------------------------------------------------------------

def _console_script() -> Path:
    exe = Path(sys.executable).with_name("lacero-server")
    if not exe.exists():
        exe = Path(__file__).resolve().parents[1] / ".venv" / "bin" / "lacero-server"
    assert exe.exists(), exe
    return exe


def test_console_script_valid_run(tmp_path, slab_obj, unit_out):
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, *stroke()])
    out, report = tmp_path / "torn.obj", tmp_path / "report.json"
    proc = subprocess.run([str(_console_script()), "tear", str(slab_obj), str(g), "--width", "0",
                           "--out", str(out), "--report", str(report)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {out}" in proc.stdout
    assert out.read_bytes() == unit_out.read_bytes()  # the same as in-process
    r = json.loads(report.read_text())
    assert r["steps"] == expected_steps(stroke()) and len(r["step_ms"]) == r["steps"]


def test_console_script_bad_gesture(tmp_path, slab_obj):
    s = sample(1)
    s["q"][0] = float("nan")
    g = write_gesture(tmp_path / "gesture.jsonl", [HEADER, sample(0), s])
    folder = tmp_path / "result"
    folder.mkdir()
    proc = subprocess.run([str(_console_script()), "tear", str(slab_obj), str(g), "--width", "0",
                           "--out", str(folder / "torn.obj"), "--report", str(folder / "report.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert f"{g}:3:" in lines[0] and "NaN" in lines[0]
    assert proc.stdout == ""
    assert list(folder.iterdir()) == []
