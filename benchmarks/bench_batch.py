"""`atlasseg batch`: throughput with 1 and 2 local workers, and per-case overhead.

Every row is a fresh process (the CLI, or a plain loop over ``segment``), so thread
settings and imports are those a user gets. "segment loop" is the work of ``atlasseg segment
-o X --report R`` for each case (read patient, segment, write mesh and report) with the atlas
read once: the strict baseline for the batch's own overhead (planning, resume checks,
fingerprints, summary). The montage is timed on its own. CPU is user+system of the process
and its workers.

Targets: 2 workers >= 1.7x the throughput of 1; batch overhead <= 10% per case. On the
mouse set (needs ``../shared/data/mouse-ct``; not in ``--quick``): 2 workers >= 1.8x.
On a shared machine wall times depend on the load (printed with the table); CPU seconds
do not, nearly.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import ROOT, atlas, table

FAST = {
    "preset": "fast",
    "elastic": {"n_control": 300, "rounds": 1},
    "rigid": {"n_samples": 1000, "n_candidates": 4},
}

SEGMENT_LOOP = r"""
import json, sys, time
from pathlib import Path
from atlasseg.core.runs.outputs import build_report, write_outputs
from atlasseg.core.io import read_mesh
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.pipeline import segment
atlas_path, config, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
params = SegmentParams.from_json(config)
atlas = read_mesh(atlas_path, require_labels=True)
t0 = time.perf_counter()
for p in sys.argv[4:]:
    patient = read_mesh(p)
    res = segment(atlas, patient, params)
    output = out / (Path(p).stem + ".vtp")
    report = build_report(res, atlas_path=atlas_path, patient_path=p, output=output)
    write_outputs(res, output, report, out / (Path(p).stem + ".report.json"))
print(json.dumps({"loop_s": time.perf_counter() - t0}))
"""


def _make_cohort(d: Path, quick: bool) -> tuple[Path, Path, list[Path], str]:
    from atlasseg.core.io import write_mesh
    from atlasseg.core.runs.validate import CaseSpec, make_case
    from tests.helpers import decimated_atlas

    n_atlas, n_patient, n_cases = (6000, 3000, 4) if quick else (12000, 8000, 6)
    atl = decimated_atlas(atlas(), n_atlas)
    write_mesh(atl, d / "atlas.vtp")
    patients = []
    for i in range(n_cases):
        path = d / f"case{i:02d}.vtp"
        write_mesh(make_case(atl, CaseSpec(seed=200 + i, patient_points=n_patient)).patient, path)
        patients.append(path)
    cfg = d / "params.json"
    cfg.write_text(json.dumps(FAST if quick else {}))
    desc = (
        f"{n_cases} synthetic cases, atlas {atl.n_points} vertices, patients ~{n_patient} vertices, "
        f"{'fast test config' if quick else 'default parameters'}"
    )
    return d / "atlas.vtp", cfg, patients, desc


def _mouse_cohort(d: Path) -> tuple[Path, list[Path], str] | None:
    """A_J (labelled by octant, a stand-in atlas) and the other 4 strains as patients: the
    bench_scaling mouse surfaces (``common.mouse_surfaces``). None without
    ``../shared/data/mouse-ct``."""
    from benchmarks.common import MOUSE, mouse_surfaces

    if not MOUSE.exists():
        return None
    made = mouse_surfaces(d, ("A_J", "C57BL6_J", "DBA_2J", "CAST_EIJ", "FVB_NJ"))
    sizes = [n for _, n in made]
    desc = (
        f"mouse set: A_J ({sizes[0]:,} vertices, octant labels) -> 4 strains "
        f"({min(sizes[1:]):,}-{max(sizes[1:]):,} vertices), default parameters"
    )
    return made[0][0], [path for path, _ in made[1:]], desc


def _mouse_rows(d: Path, cli: list[str], env: dict) -> list[str]:
    """Batch of the mouse set with 1 and 2 workers (threads capped per worker by the
    batch): the issue's ">= 1.8x" row. Empty without the shared data."""
    cohort = _mouse_cohort(d)
    if cohort is None:
        return ["mouse set: skipped (../shared/data/mouse-ct not found)"]
    atlas_path, patients, desc = cohort
    rows, walls = [], {}
    for key, workers, extra in (("w1", 1, []), ("w1t1", 1, ["--threads", "1"]), ("w2", 2, [])):
        out = d / f"mouse_{key}"
        wall, cpu, _ = _timed(
            cli
            + [
                "batch",
                str(atlas_path),
                *map(str, patients),
                "-o",
                str(out),
                "--workers",
                str(workers),
                "-q",
                "--no-montage",
                *extra,
            ],
            env,
        )
        walls[key] = wall
        rows.append(
            [
                f"mouse batch --workers {workers} {' '.join(extra)}".strip(),
                workers,
                f"{wall:.1f}",
                f"{cpu:.1f}",
                f"{len(patients) / wall * 60:.1f}",
                f"{wall / len(patients):.2f}",
            ]
        )
    load = os.getloadavg()[0]
    return [
        f"{desc}; load average {load:.1f} after",
        "",
        table(["run", "workers", "wall s", "CPU s", "cases/min", "wall s/case"], rows),
        "",
        table(
            ["figure", "measured", "target"],
            [
                [
                    "mouse set: 2 workers vs 1 (1 worker with the default 2 threads)",
                    f"{walls['w1'] / walls['w2']:.2f}x",
                    ">= 1.8x",
                ],
                [
                    "mouse set: 2 workers vs 1 worker on 1 thread (the per-worker cap)",
                    f"{walls['w1t1'] / walls['w2']:.2f}x",
                    "-",
                ],
            ],
        ),
    ]


def _timed(cmd: list[str], env: dict) -> tuple[float, float, str]:
    """(wall s, CPU s of the process tree, stdout)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, check=False, cwd=ROOT, env=env, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(cmd[:4])}...: exit {proc.returncode}: {proc.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, proc.stdout


def _cases_in_flight(outdir: Path) -> float:
    """Mean number of cases running at once between the first start and the last finish."""
    from datetime import datetime

    spans = []
    for rep in outdir.glob("*.report.json"):
        r = json.loads(rep.read_text())
        spans.append((datetime.fromisoformat(r["started_utc"]), datetime.fromisoformat(r["finished_utc"])))
    busy = sum((b - a).total_seconds() for a, b in spans)
    return busy / (max(b for _, b in spans) - min(a for a, _ in spans)).total_seconds()


def run(quick: bool = False) -> str:
    from atlasseg.core.runs.batch import default_workers

    py = sys.executable
    cli = [py, "-m", "atlasseg"]
    base_env = dict(os.environ, PYVISTA_OFF_SCREEN="true")
    blas1 = dict(base_env, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        d = Path(tmp)
        atlas_path, cfg, patients, desc = _make_cohort(d, quick)
        n = len(patients)
        rows, walls, cpus = [], {}, {}

        def batch(label, workers, env, key, montage=False):
            out = d / key
            cmd = (
                cli
                + [
                    "batch",
                    str(atlas_path),
                    *map(str, patients),
                    "-o",
                    str(out),
                    "--config",
                    str(cfg),
                    "--workers",
                    str(workers),
                    "-q",
                ]
                + ([] if montage else ["--no-montage"])
            )
            wall, cpu, _ = _timed(cmd, env)
            walls[key] = wall
            cpus[key] = cpu
            rows.append(
                [
                    label,
                    workers,
                    f"{wall:.1f}",
                    f"{cpu:.1f}",
                    f"{n / wall * 60:.1f}",
                    f"{wall / n:.2f}",
                ]
            )
            return out

        def loop(label, env, key):
            out = d / key
            out.mkdir()
            wall, cpu, stdout = _timed(
                [py, "-c", SEGMENT_LOOP, str(atlas_path), str(cfg), str(out), *map(str, patients)],
                env,
            )
            walls[key] = wall
            cpus[key] = cpu
            walls[key + "_inner"] = json.loads(stdout.strip().splitlines()[-1])["loop_s"]
            rows.append([label, 1, f"{wall:.1f}", f"{cpu:.1f}", f"{n / wall * 60:.1f}", f"{wall / n:.2f}"])

        loop("segment loop (default threads)", base_env, "seg")
        batch("batch --workers 1 (default threads)", 1, base_env, "b1")
        loop("segment loop (BLAS 1 thread)", blas1, "seg_blas1")
        batch("batch --workers 1 (BLAS 1 thread)", 1, blas1, "b1_blas1")
        out2 = batch("batch --workers 2", 2, base_env, "b2")
        in_flight = _cases_in_flight(out2)
        # montage (and the resume scan) on the finished cohort
        t0 = time.perf_counter()
        _timed(
            cli
            + [
                "batch",
                str(atlas_path),
                *map(str, patients),
                "-o",
                str(out2),
                "--config",
                str(cfg),
                "--resume",
                "-q",
            ],
            base_env,
        )
        montage_s = time.perf_counter() - t0
        # one `atlasseg segment` process per case, for reference (interpreter + atlas each time)
        seg_cli = 0.0
        for p in patients[:2]:
            wall, _, _ = _timed(
                cli
                + [
                    "segment",
                    str(atlas_path),
                    str(p),
                    "-o",
                    str(d / "one.vtp"),
                    "--report",
                    str(d / "one.json"),
                    "--config",
                    str(cfg),
                    "-q",
                ],
                base_env,
            )
            seg_cli += wall
        seg_cli_per_case = seg_cli / 2
        mouse_lines = [] if quick else _mouse_rows(d, cli, base_env)
    load1 = os.getloadavg()[0]
    headers = ["run", "workers", "wall s", "CPU s", "cases/min", "wall s/case"]
    lines = [
        f"{desc}; {default_workers()} cores; load average {load0:.1f} -> {load1:.1f}",
        "",
        table(headers, rows),
        "",
    ]
    sp_default = walls["b1"] / walls["b2"]
    sp_fair = min(walls["b1"], walls["b1_blas1"]) / walls["b2"]
    over_default = walls["b1"] / walls["seg"] - 1
    over_blas1 = walls["b1_blas1"] / walls["seg_blas1"] - 1
    summary = [
        ["2 vs 1 worker (1 worker with default threads)", f"{sp_default:.2f}x", ">= 1.7x"],
        ["2 vs 1 worker (best 1-worker run)", f"{sp_fair:.2f}x", ">= 1.7x"],
        ["batch overhead vs segment loop (default threads)", f"{over_default:+.1%}", "<= 10%"],
        ["batch overhead vs segment loop (BLAS 1 thread)", f"{over_blas1:+.1%}", "<= 10%"],
        [
            "batch CPU overhead vs segment loop (default threads)",
            f"{cpus['b1'] / cpus['seg'] - 1:+.1%}",
            "<= 10%",
        ],
        [
            "batch CPU overhead vs segment loop (BLAS 1 thread)",
            f"{cpus['b1_blas1'] / cpus['seg_blas1'] - 1:+.1%}",
            "<= 10%",
        ],
        [
            "CPU of 2 workers / best 1 worker (1.00 = no parallel overhead)",
            f"{cpus['b2'] / min(cpus['b1'], cpus['b1_blas1']):.2f}",
            "-",
        ],
        [
            "cases in flight with 2 workers (from the reports' start/finish times)",
            f"{in_flight:.2f}",
            "2.00",
        ],
        ["montage + resume scan of the cohort", f"{montage_s:.1f} s", "-"],
        ["`atlasseg segment` process per case (reference)", f"{seg_cli_per_case:.2f} s/case", "-"],
    ]
    lines.append(table(["figure", "measured", "target"], summary))
    if mouse_lines:
        lines += [""] + mouse_lines
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small cohort, fast parameters")
    print(run(quick=ap.parse_args().quick))
