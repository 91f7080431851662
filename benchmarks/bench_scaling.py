"""Scaling: `segment` with the bundled 60k atlas on patients from 25k to 650k vertices.

Each run is a separate process, so the peak memory (VmHWM of that process) is that of one
segment run, reading the meshes included.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.common import ROOT, atlas, table

CHILD = r"""
import json, sys, time
from atlasseg.core.io import read_mesh
from atlasseg.core.pipeline import segment
atlas = read_mesh(sys.argv[1], require_labels=True)
patient = read_mesh(sys.argv[2])
t0 = time.perf_counter()
res = segment(atlas, patient)
wall = time.perf_counter() - t0
# VmHWM, not ru_maxrss: Linux keeps ru_maxrss across exec, so it would report the parent's peak
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")) / 1024
print(json.dumps({"wall": wall, "timings": res.timings, "rss_mb": hwm,
                  "unlabelled": int((res.mesh.labels == 0).sum())}))
"""


def run(quick: bool = False) -> str:
    from atlasseg.core.io import write_mesh
    from atlasseg.core.validate import CaseSpec, make_case

    atl = atlas()
    sizes = [25_000, 120_000] if quick else [25_000, 60_000, 120_000, 250_000, 650_000]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            case = make_case(atl, CaseSpec(seed=n, deform=0.06, patient_points=n))
            path = Path(tmp) / f"p{n}.vtp"
            write_mesh(case.patient, path)
            out = subprocess.run([sys.executable, "-c", CHILD, str(ROOT / "resources" / "skull_atlas.vtp"), str(path)],
                                 capture_output=True, text=True, cwd=ROOT, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            t = r["timings"]
            rows.append([f"{case.patient.n_points:,}", f"{r['wall']:.2f}", f"{t.get('rigid', 0):.2f}",
                         f"{t.get('elastic', 0):.2f}", f"{t.get('labels', 0):.2f}", f"{r['rss_mb']:.0f}",
                         r["unlabelled"]])
    return table(["patient vertices", "segment s", "rigid s", "elastic s", "transfer s", "peak MB",
                  "unlabelled"], rows)


if __name__ == "__main__":
    print(run())
