"""Scaling: `segment` with the bundled 60k atlas on patients from 25k to 2M vertices, and a
mouse micro-CT pair.

Each run is the whole CLI call (``atlasseg segment ATLAS PATIENT -o OUT``) in its own
process: start-up, reading, the stages and writing. "peak MB" is that process's VmHWM
(the child's own peak; ``/usr/bin/time``-style accounting would include the parent's).

* Human rows: synthetic patients of the validation tool (new tessellation of the atlas,
  smooth deformation, any pose); the 2M row is the 120k patient split twice into four
  triangles per triangle (midpoints) plus 0.01 mm noise, like a fine CT isosurface.
* Mouse row (needs ``../shared/data/mouse-ct``, skipped without it): bone surfaces at
  threshold 40 of the A_J and DBA_2J micro-CT volumes (~137k vertices each, with the inner
  cortex, ossicles and specks), A_J labelled by octant of its principal frame as a stand-in
  atlas; the row reports whether the rigid stage flagged a failure and how many vertices
  were uncertain.

"geometry" is the patient's normals, vertex areas and signed volume when the pipeline
computes them; the CLI computes them on its reader thread while scipy and the registration
import and hands them over, so they are in "start+I/O" (and the column is 0). "labels"
includes the landmarks, transferred on a thread alongside the labels. "load" is the
1-minute load average when the run started: on the 2 shared cores the times grow with it,
so compare rows of one run, not figures of different days.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import MOUSE, ROOT, atlas, mouse_surfaces, subdivide, table

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from atlasseg.core.cli import main
code = main(["segment", sys.argv[1], sys.argv[2], "-o", sys.argv[3], "--report", sys.argv[4], "-q"])
wall = time.perf_counter() - t0
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")) / 1024
print(json.dumps({"code": code, "wall": wall, "rss_mb": hwm}))
"""


def _load() -> str:
    """The 1-minute load average (the 2 cores are shared: figures scale with it)."""
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def _run(atlas_path: Path, patient_path: Path, tmp: Path) -> dict:
    out, rep = tmp / "out.vtp", tmp / "out.report.json"
    load = _load()
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(atlas_path), str(patient_path), str(out), str(rep)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    r["process"] = time.perf_counter() - t0  # including the interpreter's start
    r["load"] = load
    r["report"] = json.loads(rep.read_text())
    return r


def _row(name: str, r: dict) -> list:
    t, rep = r["report"]["timings_s"], r["report"]
    return [
        name,
        f"{r['process']:.2f}",
        f"{t.get('input', 0):.2f}",
        f"{t.get('rigid', 0):.2f}",
        f"{t.get('elastic', 0):.2f}",
        f"{t.get('labels', 0):.2f}",
        f"{r['process'] - t.get('total', 0):.2f}",
        f"{r['rss_mb']:.0f}",
        "yes" if rep["rigid"].get("failed") else "no",
        rep["transfer"]["n_uncertain"],
        r["load"],
    ]


def _mouse_surfaces(tmp: Path):
    """(atlas path, patient path, their vertex counts): A_J labelled by octant, DBA_2J."""
    (pa, na), (pb, nb) = mouse_surfaces(tmp, ("A_J", "DBA_2J"))
    return pa, pb, na, nb


def run(quick: bool = False) -> str:
    from atlasseg.core.io import write_mesh
    from atlasseg.core.mesh import LabelledMesh
    from atlasseg.core.runs.validate import CaseSpec, make_case

    atl = atlas()
    atlas_path = ROOT / "resources" / "skull_atlas.vtp"
    sizes = [25_000, 120_000] if quick else [25_000, 60_000, 120_000, 250_000, 650_000]
    rows = []
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        p120 = None
        for n in sizes:
            case = make_case(atl, CaseSpec(seed=n, deform=0.06, patient_points=n))
            path = tmp / f"p{n}.vtp"
            write_mesh(case.patient, path)
            p120 = case.patient if n == 120_000 else p120
            rows.append(_row(f"human {case.patient.n_points:,}", _run(atlas_path, path, tmp)))
        if not quick and p120 is not None:
            pts, faces = subdivide(*subdivide(p120.points, p120.faces))
            pts = pts + np.random.default_rng(0).normal(scale=0.01, size=pts.shape)
            path = tmp / "p2m.vtp"
            write_mesh(LabelledMesh(pts, faces), path)
            rows.append(_row(f"human {len(pts):,} (120k split twice)", _run(atlas_path, path, tmp)))
        if MOUSE.exists():
            a_path, b_path, na, nb = _mouse_surfaces(tmp)
            rows.append(_row(f"mouse A_J {na:,} -> DBA_2J {nb:,}", _run(a_path, b_path, tmp)))
        else:
            rows.append([f"mouse pair: skipped ({MOUSE} not found)"] + [""] * 10)
    return table(
        [
            "case",
            "CLI s",
            "geometry s",
            "rigid s",
            "elastic s",
            "labels s",
            "start+I/O s",
            "peak MB",
            "flagged failed",
            "uncertain",
            "load",
        ],
        rows,
    )


if __name__ == "__main__":
    print(run())
