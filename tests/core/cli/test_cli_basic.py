"""The ``atlasseg`` CLI (``info``, ``atlas-from-parts``) run as a subprocess, as users run it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from atlasseg.core.io import read_color_table, read_mesh
from tests.helpers import BAD_INPUTS, assert_one_line_error, make_bad_input
from tests.helpers import run_cli as run

SMALL = ["FMA53647.stl", "FMA53648.stl", "FMA53645.stl", "FMA53646.stl"]


def parse_info_labels(stdout: str) -> dict[str, int]:
    """name -> vertex count from the label table that ``atlasseg info`` prints."""
    rows = {}
    lines = stdout.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.split()[:2] == ["id", "name"])
    for ln in lines[start + 1 :]:
        tok = ln.split()
        # id, name words..., #colour, vertices, area
        rows[" ".join(tok[1:-3])] = int(tok[-2])
    return rows


# ---------------------------------------------------------------------------------------
# info
# ---------------------------------------------------------------------------------------
def test_info_lists_the_bones_of_the_bundled_atlas(default_atlas_path):
    proc = run("info", default_atlas_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    atlas = read_mesh(default_atlas_path)
    assert f"points      {atlas.n_points}" in proc.stdout
    assert "24 in table, 100.0% of vertices labelled" in proc.stdout
    rows = parse_info_labels(proc.stdout)
    counts = atlas.label_counts()
    assert rows == {lab.name: counts.get(lab.id, 0) for lab in atlas.table}
    assert rows["mandible"] > 1000 and rows["upper teeth"] > 0


def test_info_json(default_atlas_path):
    proc = run("info", default_atlas_path, "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["has_labels"] is True
    assert len(info["labels"]) == 24
    assert sum(lab["vertices"] for lab in info["labels"]) == info["points"]
    assert {"frontal bone", "mandible", "lower teeth"} <= {lab["name"] for lab in info["labels"]}


def test_info_of_an_unlabelled_part(bones_dir):
    proc = run("info", bones_dir / "FMA53647.stl")
    assert proc.returncode == 0, proc.stderr
    assert "points      514" in proc.stdout
    assert "faces       1024" in proc.stdout
    assert "components  1" in proc.stdout
    assert "none (no 'label' array)" in proc.stdout


# ---------------------------------------------------------------------------------------
# bad input: exactly one line on stderr, exit 2, no traceback
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def info_of_bad_inputs(request, tmp_path_factory, bones_dir):
    """``kind -> (path, CompletedProcess)``: ``atlasseg info`` on each bad input the selected
    ``test_info_bad_input`` cases name, two runs at a time (a run is mostly the one-core start
    of Python, numpy and VTK)."""
    from concurrent.futures import ThreadPoolExecutor

    prefix = f"{request.node.nodeid}::test_info_bad_input["
    kinds = sorted({item.callspec.params["kind"] for item in request.session.items if item.nodeid.startswith(prefix)})
    paths = {kind: make_bad_input(kind, tmp_path_factory.mktemp(kind), bones_dir) for kind in kinds}
    with ThreadPoolExecutor(max_workers=2) as pool:
        procs = dict(zip(kinds, pool.map(lambda kind: run("info", paths[kind]), kinds)))
    return {kind: (paths[kind], procs[kind]) for kind in kinds}


@pytest.mark.slow
@pytest.mark.parametrize("kind", sorted(BAD_INPUTS))
def test_info_bad_input(kind, info_of_bad_inputs):
    path, proc = info_of_bad_inputs[kind]
    assert_one_line_error(proc, path.name, BAD_INPUTS[kind][1])


def test_info_quads_are_triangulated(tmp_path):
    import pyvista as pv

    pv.Plane(i_resolution=3, j_resolution=2).save(tmp_path / "quads.vtk")
    proc = run("info", tmp_path / "quads.vtk")
    assert proc.returncode == 0, proc.stderr
    assert "faces       12" in proc.stdout


def test_info_warns_once_about_label_ids_missing_from_the_table(tmp_path, bones_dir):

    mesh = read_mesh(bones_dir / "FMA53647.stl")
    poly = mesh.to_pyvista()
    poly.point_data["label"] = (np.arange(mesh.n_points) % 2 + 1).astype(np.int32)
    poly.save(tmp_path / "bare.vtp")  # labels, but no label_ids/names/colours
    proc = run("info", tmp_path / "bare.vtp")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("atlasseg: warning: label ids [1, 2]")
    rows = parse_info_labels(proc.stdout)
    assert rows == {"label 1": 257, "label 2": 257}


def test_unknown_command_and_missing_argument_exit_2():
    assert run("frobnicate").returncode == 2
    assert run("info").returncode == 2
    assert run("--version").stdout.startswith("atlasseg ")


# ---------------------------------------------------------------------------------------
# atlas-from-parts
# ---------------------------------------------------------------------------------------
def test_atlas_from_parts_concat(bones_dir, tmp_path):
    out = tmp_path / "small.vtp"
    parts = [bones_dir / f for f in SMALL]
    proc = run("atlas-from-parts", *parts, "--names", bones_dir / "parts.csv", "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"wrote {out}: 2215 points" in proc.stdout
    atlas = read_mesh(out, require_labels=True)
    names = ["right nasal bone", "left nasal bone", "right lacrimal bone", "left lacrimal bone"]
    assert atlas.table.names == names
    assert read_color_table(tmp_path / "small.ctbl").names == names  # Slicer sidecar
    start = 0
    for lid, path in enumerate(parts, 1):
        part = read_mesh(path)
        stop = start + part.n_points
        np.testing.assert_array_equal(atlas.points[start:stop], part.points)
        assert (atlas.labels[start:stop] == lid).all()
        start = stop


@pytest.mark.slow
def test_atlas_from_parts_union_with_glob_and_headerless_csv(bones_dir, tmp_path):
    names = tmp_path / "names.csv"
    names.write_text("FMA53647.stl,nasal bones,#ff0000\nFMA53648.stl,nasal bones,#00ff00\n")
    out = tmp_path / "nose.ply"
    proc = run(
        "atlas-from-parts",
        bones_dir / "FMA5364[78].stl",
        "--names",
        names,
        "--surface",
        "union",
        "--voxel-size",
        "1.0",
        "-o",
        out,
    )
    assert proc.returncode == 0, proc.stderr
    atlas = read_mesh(out, require_labels=True)
    assert atlas.table.names == ["nasal bones"]
    assert atlas.table.get(1).color == (255, 0, 0)
    assert atlas.labelled_fraction == 1.0
    info = run("info", out)
    assert parse_info_labels(info.stdout) == {"nasal bones": atlas.n_points}


BAD_PARTS_CASES = [
    "missing_dir",
    "parent_is_file",
    "proc",
    "missing_part",
    "no_glob_match",
    "bad_part",
    "missing_csv",
    "bad_csv",
    "target_points",
    "voxel_size",
]


def bad_parts_case(case: str, tmp_path: Path, bones_dir: Path) -> tuple[list, Path, str]:
    """``(atlas-from-parts arguments, output path, needle of the error)`` of a bad-input case,
    its files written in ``tmp_path``."""
    part = bones_dir / "FMA53647.stl"
    out = tmp_path / "atlas.vtp"
    args = ["atlas-from-parts", part]
    needle = ""
    if case == "missing_dir":
        out, needle = tmp_path / "nope" / "atlas.vtp", "does not exist"
    elif case == "parent_is_file":
        (tmp_path / "file").write_text("x")
        out, needle = tmp_path / "file" / "atlas.vtp", "not a directory"
    elif case == "proc":  # unwritable even for root
        out, needle = Path("/proc/atlasseg-test.vtp"), "cannot write /proc/atlasseg-test.vtp"
    elif case == "missing_part":
        args.append(tmp_path / "gone.stl")
        needle = "gone.stl: no such file"
    elif case == "no_glob_match":
        args.append(tmp_path / "*.stl")
        needle = "no files match"
    elif case == "bad_part":
        (tmp_path / "bad.stl").write_bytes(part.read_bytes()[:1000])
        args.append(tmp_path / "bad.stl")
        needle = "bad.stl: truncated"
    elif case == "missing_csv":
        args += ["--names", tmp_path / "names.csv"]
        needle = "names.csv: no such file"
    elif case == "bad_csv":
        (tmp_path / "names.csv").write_text("FMA53647.stl,bone,#12345g\n")
        args += ["--names", tmp_path / "names.csv"]
        needle = "names.csv:1: cannot read colour"
    elif case == "target_points":
        args += ["--target-points", "5"]
        needle = "--target-points"
    elif case == "voxel_size":
        args += ["--surface", "union", "--voxel-size", "-1"]
        needle = "voxel size must be a positive number"
    return [*args, "-o", out], out, needle


@pytest.fixture(scope="module")
def bad_parts_runs(request, tmp_path_factory, bones_dir):
    """``case -> (folder, output path, needle, CompletedProcess)`` for the selected
    ``test_atlas_from_parts_bad_input`` cases, two runs at a time (as ``info_of_bad_inputs``)."""
    from concurrent.futures import ThreadPoolExecutor

    prefix = f"{request.node.nodeid}::test_atlas_from_parts_bad_input["
    cases = sorted({item.callspec.params["case"] for item in request.session.items if item.nodeid.startswith(prefix)})
    dirs = {case: tmp_path_factory.mktemp(case) for case in cases}
    made = {case: bad_parts_case(case, dirs[case], bones_dir) for case in cases}
    with ThreadPoolExecutor(max_workers=2) as pool:
        procs = dict(zip(cases, pool.map(lambda case: run(*made[case][0]), cases)))
    return {case: (dirs[case], *made[case][1:], procs[case]) for case in cases}


@pytest.mark.slow
@pytest.mark.parametrize("case", BAD_PARTS_CASES)
def test_atlas_from_parts_bad_input(case, bad_parts_runs):
    tmp_path, out, needle, proc = bad_parts_runs[case]
    assert_one_line_error(proc, needle)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) in ([], ["file"], ["bad.stl"], ["names.csv"])


def test_atlas_from_parts_unknown_output_format_fails_before_building(bones_dir, tmp_path):
    proc = run("atlas-from-parts", bones_dir / "FMA53647.stl", "-o", tmp_path / "atlas.obj")
    assert_one_line_error(proc, "unknown output format")


@pytest.mark.slow
def test_atlas_from_all_bodyparts3d_parts(parts_dir, tmp_path):
    """The documented recipe: the whole BodyParts3D skull, union surface, named by parts.csv."""
    import csv

    out = tmp_path / "skull.vtp"
    proc = run(
        "atlas-from-parts",
        parts_dir / "*.stl",
        "--names",
        parts_dir / "parts.csv",
        "--surface",
        "union",
        "-o",
        out,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    with open(parts_dir / "parts.csv", newline="") as fh:
        name_of = {row["file"]: row["name"] for row in csv.DictReader(fh)}
    names = [name_of[f] for f in sorted(name_of)]  # the glob's (sorted) order
    assert len(set(names)) == len(names) == 51
    atlas = read_mesh(out, require_labels=True)
    assert atlas.table.names == names  # one label per part, in the order of the files
    assert atlas.labelled_fraction == 1.0
    info = run("info", out)
    assert info.returncode == 0 and info.stderr == ""
    rows = parse_info_labels(info.stdout)
    assert set(rows) == set(names)
    counts = atlas.label_counts()
    assert rows == {lab.name: counts.get(lab.id, 0) for lab in atlas.table}
    for bone in ("frontal bone", "mandible", "occipital bone", "vomer"):
        assert rows[bone] > 0


@pytest.mark.parametrize("ext", [".stl", ".off"])
def test_atlas_from_parts_refuses_formats_without_labels(bones_dir, tmp_path, ext):
    """STL and OFF would keep the geometry only: the atlas would silently lose its labels."""
    proc = run("atlas-from-parts", bones_dir / "FMA53647.stl", "-o", tmp_path / f"atlas{ext}")
    assert_one_line_error(proc, ext)
    assert list(tmp_path.iterdir()) == []
