"""Elastic stage: our control-point thin-plate spline against a dense scipy RBF.

Data: the vertices of the real BodyParts3D skull (51 bones and teeth, mm) under a known
smooth warp (an anisotropic scaling plus sinusoids of 6 mm amplitude). For each size N:

* **dense** = ``scipy.interpolate.RBFInterpolator(x, T(x), kernel="linear", degree=1)``:
  every one of the N points is a centre (scipy's "linear" kernel is ``-r``; with an affine
  part it is the same spline as our ``U(r) = r``), then evaluated on the same N points;
* **ours** = :func:`atlasseg.core.registration.elastic.fit_tps` on ``min(N, 2000)`` farthest-point control
  points (interpolating, smoothing 0) and chunked evaluation on the N points. "fit s"
  includes the farthest-point sampling. The last rows fit once on 20,000 skull vertices
  and evaluate 60k, 120k and 650k points (beyond the skull's 219k vertices: jittered
  copies).

Each case runs in its own subprocess; "peak MB" is the growth of that process's maximum
resident set (``ru_maxrss``) over the fit and evaluation. "held-out err" is the RMS
distance to the true warp on 5,000 other skull vertices (mm). The dense peer is not run
where its N x N system (scipy keeps the matrix and its LU factor, ~16 N^2 bytes) would pass
4 GB: those rows say "OOM-guarded", and the table ends with the N where the dense method
would exhaust this machine's available memory.

Run ``python -m benchmarks.bench_tps`` (full) or call ``run(quick=True)`` (< 60 s).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SHARED = Path(os.environ.get("ATLASSEG_SHARED", ROOT.parent / "shared")) / "data"
PARTS_DIR = SHARED / "bodyparts3d-skull"
N_CONTROL = 2000
DENSE_GUARD_BYTES = 4 * 2**30
HELD_OUT = 5000


def true_warp(x: np.ndarray, centre: np.ndarray) -> np.ndarray:
    y = x - centre
    d = np.stack(
        [
            np.sin(y[:, 1] / 35.0 + 0.3),
            0.8 * np.cos(y[:, 2] / 40.0),
            np.sin(y[:, 0] / 45.0 + y[:, 1] / 60.0),
        ],
        axis=1,
    )
    return centre + y @ np.diag([1.04, 0.97, 1.02]) + 6.0 * d


def _skull_points() -> np.ndarray:
    from atlasseg.core.io import read_mesh

    files = sorted(PARTS_DIR.glob("*.stl"))
    if not files:
        raise SystemExit(f"bench_tps: no STL files in {PARTS_DIR}")
    return np.vstack([read_mesh(f).points for f in files])


def _dense_bytes(n: int) -> int:
    return 16 * (n + 4) ** 2


def _available_bytes() -> int:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 * 2**30


# ---------------------------------------------------------------------------------------
# one case, in a child process
# ---------------------------------------------------------------------------------------
def _case(method: str, n_fit: int, n_eval: int, data_path: str) -> dict:
    import resource

    from atlasseg.core.registration.elastic import farthest_point_sampling, fit_tps

    data = np.load(data_path)
    pts, held, centre = data["points"], data["held"], data["centre"]
    fit_pts = pts[:n_fit]
    eval_pts = pts[:n_eval] if n_eval <= len(pts) else np.resize(pts, (n_eval, 3))
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    if method == "dense":
        from scipy.interpolate import RBFInterpolator

        rbf = RBFInterpolator(fit_pts, true_warp(fit_pts, centre), kernel="linear", degree=1)
        t_fit = time.perf_counter() - t0
        rbf(eval_pts)
        elapsed = time.perf_counter() - t0
        pred = rbf(held)
    else:
        idx = farthest_point_sampling(fit_pts, min(N_CONTROL, n_fit), seed=0)
        ctrl = fit_pts[idx]
        spline = fit_tps(ctrl, true_warp(ctrl, centre), smoothing=0.0)
        t_fit = time.perf_counter() - t0
        spline(eval_pts)
        elapsed = time.perf_counter() - t0
        pred = spline(held)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    err = float(np.sqrt(np.mean(np.sum((pred - true_warp(held, centre)) ** 2, axis=1))))
    return {"time": elapsed, "fit": t_fit, "peak_mb": max(0, peak - base) / 1024.0, "err": err}


def _run_case(method: str, n_fit: int, n_eval: int, data_path: str) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.bench_tps", "--case", method]
    cmd += [str(n_fit), str(n_eval), data_path]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        return {"error": (out.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> str:
    """Run the benchmark and return a markdown table."""
    from benchmarks.common import table

    rng = np.random.default_rng(0)
    skull = _skull_points()
    order = rng.permutation(len(skull))
    held = skull[order[:HELD_OUT]]
    pts = skull[order[HELD_OUT:]]
    # more evaluation points than the skull has: jittered copies of its vertices
    if len(pts) < 650_000:
        reps = int(math.ceil(650_000 / len(pts)))
        copies = [pts + rng.normal(scale=0.3, size=pts.shape) for _ in range(reps - 1)]
        pts = np.vstack([pts] + copies)
    centre = skull.mean(axis=0)
    sizes = [1000, 2000, 4000] if quick else [1000, 2000, 5000, 10000, 20000]
    big = [60_000, 120_000, 650_000]

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "points.npz")
        np.savez(path, points=pts, held=held, centre=centre)
        for n in sizes:
            for method in ("dense", "ours"):
                if method == "dense" and _dense_bytes(n) > DENSE_GUARD_BYTES:
                    need = f"OOM-guarded at N={n} (needs ~{_dense_bytes(n) / 2**30:.1f} GB)"
                    rows.append([method, n, n, "-", "-", need, "-"])
                    continue
                res = _run_case(method, n, n, path)
                rows.append(_row(method, n, n, res))
        for n in big:
            rows.append(_row("ours", N_CONTROL * 10, n, _run_case("ours", N_CONTROL * 10, n, path)))
    avail = _available_bytes()
    n_max = int(math.sqrt(avail / 16.0))
    headers = ["method", "N fit", "N eval", "fit s", "fit+eval s", "peak MB", "held-out err mm"]
    note = (
        f"\nDense RBF needs ~16 N^2 bytes: with {avail / 2**30:.1f} GB available it raises "
        f"MemoryError above N ~ {n_max:,}; ours fits {N_CONTROL} control points "
        f"(~{24 * (N_CONTROL + 4) ** 2 / 2**20:.0f} MB) whatever N and evaluates in small cache-sized blocks."
    )
    return table(headers, rows) + "\n" + note


def _row(method: str, n_fit: int, n_eval: int, res: dict) -> list:
    if "error" in res:
        return [method, n_fit, n_eval, "-", "-", res["error"][:60], "-"]
    t, mb, err = f"{res['time']:.2f}", f"{res['peak_mb']:.0f}", f"{res['err']:.3f}"
    return [method, n_fit, n_eval, f"{res['fit']:.2f}", t, mb, err]


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--case":
        method, data_path = sys.argv[2], sys.argv[5]
        print(json.dumps(_case(method, int(sys.argv[3]), int(sys.argv[4]), data_path)))
    else:
        print(run(quick="--quick" in sys.argv))
