"""Rigid stage: our robust similarity ICP against VTK's and Open3D's ICP.

Every method gets the same trials: a real skull (the bodyparts3d bones, mm) as a 60k-point
source and a 120k-point target made of other vertices of the same skull under a random
similarity: any rotation (uniform on SO(3)), scale 0.5-2x (log-uniform), a random shift, and
Gaussian noise of 0.2% of the target's bounding diagonal. Peers start from the centroid
alignment (their usual use); ours uses its own global start.

A trial succeeds when the rotation error is < 1 degree, the scale error < 1% and the mapped
source centroid lands within 1% of the target diagonal ("translation error" below).

A second table runs the mouse micro-CT pairs (real CT surfaces with inner cortex, ossicles
and specks; ``../shared/data/mouse-ct``, skipped without it), scored by manual landmarks.

Run ``python -m benchmarks.bench_icp`` (full) or call ``run(quick=True)`` (one mouse pair).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from atlasseg.core.registration.rigid import RigidParams, quaternion_to_matrix, register_rigid

SHARED = Path(os.environ.get("ATLASSEG_SHARED", ROOT.parent / "shared")) / "data"
PARTS_DIR = SHARED / "bodyparts3d-skull"
YAHOO = SHARED / "yahoo-skull" / "skull.obj"
MOUSE = SHARED / "mouse-ct"
MOUSE_PAIRS = (("A_J", "DBA_2J"), ("A_J", "C57BL6_J"))

N_SOURCE = 60_000
N_TARGET = 120_000
NOISE = 0.002  # of the bounding diagonal
SUCCESS_ROT_DEG = 1.0
SUCCESS_SCALE = 0.01
SUCCESS_POS = 0.01  # of the target diagonal


# ---------------------------------------------------------------------------------------
# data and trials
# ---------------------------------------------------------------------------------------
def load_skull() -> tuple[np.ndarray, np.ndarray]:
    """(points, part index) of all bodyparts3d bones and teeth, in mm."""
    from atlasseg.core.io import read_mesh

    files = sorted(PARTS_DIR.glob("*.stl"))
    if not files:
        raise FileNotFoundError(f"no STL files in {PARTS_DIR}")
    pts, part = [], []
    for i, f in enumerate(files):
        p = read_mesh(f).points
        pts.append(p)
        part.append(np.full(len(p), i if f.name != "FMA52748.stl" else -1))  # -1: mandible
    return np.concatenate(pts), np.concatenate(part)


@dataclass
class Trial:
    source: np.ndarray
    target: np.ndarray
    R: np.ndarray
    t: np.ndarray
    s: float


def make_trials(
    points: np.ndarray,
    n: int,
    seed: int,
    *,
    target_points: np.ndarray | None = None,
    n_source: int = N_SOURCE,
    n_target: int = N_TARGET,
) -> list[Trial]:
    """Random similarity trials; ``target_points`` (default: ``points``) is what is moved."""
    rng = np.random.default_rng(seed)
    tp = points if target_points is None else target_points
    trials = []
    for _ in range(n):
        src = points[rng.choice(len(points), min(n_source, len(points)), replace=False)]
        tgt0 = tp[rng.choice(len(tp), min(n_target, len(tp)), replace=False)]
        q = rng.normal(size=4)
        R = quaternion_to_matrix(q)
        s = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
        t = rng.normal(0.0, 1.0, 3) * np.ptp(points, axis=0).max()
        tgt = s * tgt0 @ R.T + t
        diag = float(np.linalg.norm(np.ptp(tgt, axis=0)))
        tgt = tgt + rng.normal(0.0, NOISE * diag, tgt.shape)
        trials.append(Trial(src, tgt, R, t, s))
    return trials


def errors(trial: Trial, M: np.ndarray) -> tuple[float, float, float]:
    """(rotation error deg, relative scale error, centroid error / target diagonal)."""
    A = M[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    R = A / s
    c = (np.trace(R @ trial.R.T) - 1.0) / 2.0
    rot = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    centroid = trial.source.mean(axis=0)
    truth = trial.s * trial.R @ centroid + trial.t
    est = A @ centroid + M[:3, 3]
    diag = float(np.linalg.norm(np.ptp(trial.target, axis=0)))
    return rot, abs(s / trial.s - 1.0), float(np.linalg.norm(est - truth)) / diag


# ---------------------------------------------------------------------------------------
# methods: each returns a (4, 4) source -> target matrix
# ---------------------------------------------------------------------------------------
def ours(source, target, **kw) -> np.ndarray:
    return register_rigid(source, target, params=RigidParams(scale=True, **kw)).matrix


def vtk_icp(source, target) -> np.ndarray:
    """vtkIterativeClosestPointTransform, similarity mode, starting by matching centroids."""
    import pyvista as pv
    import vtk

    icp = vtk.vtkIterativeClosestPointTransform()
    icp.SetSource(pv.PolyData(source))
    icp.SetTarget(pv.PolyData(target))
    icp.GetLandmarkTransform().SetModeToSimilarity()
    icp.SetMaximumNumberOfLandmarks(1000)
    icp.SetMaximumNumberOfIterations(100)
    icp.StartByMatchingCentroidsOn()
    icp.CheckMeanDistanceOn()
    icp.SetMaximumMeanDistance(1e-6)
    icp.Update()
    m = icp.GetMatrix()
    return np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])


def _import_open3d():
    """Import open3d; its pip wheel links libusb, which a bare machine may lack: if so, try
    the copy that the ``libusb-package`` wheel ships (benchmark-only dependency)."""
    try:
        import open3d
    except ImportError as exc:
        if "libusb" not in str(exc):
            raise
        import ctypes

        import libusb_package  # raises ImportError if absent

        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
        import open3d
    return open3d


def open3d_status() -> str | None:
    """None if Open3D imports, else why not."""
    try:
        _import_open3d()
    except (ImportError, OSError) as exc:  # not installed, or a missing shared library
        return f"not installed ({type(exc).__name__}: {str(exc)[:60]})"
    return None


def open3d_icp(source, target) -> np.ndarray:
    """open3d registration_icp, point-to-point with scaling, from the centroid alignment."""
    o3d = _import_open3d()

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    init = np.eye(4)
    init[:3, 3] = target.mean(axis=0) - source.mean(axis=0)
    diag = float(np.linalg.norm(np.ptp(target, axis=0)))
    res = o3d.pipelines.registration.registration_icp(
        src,
        tgt,
        0.05 * diag,
        init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50),
    )
    return np.asarray(res.transformation)


# ---------------------------------------------------------------------------------------
# the table
# ---------------------------------------------------------------------------------------
def measure(method, trials: list[Trial]) -> dict:
    times, rot, scl, pos, ok = [], [], [], [], 0
    for tr in trials:
        t0 = time.perf_counter()
        M = method(tr.source, tr.target)
        times.append(time.perf_counter() - t0)
        r, s, p = errors(tr, M)
        rot.append(r)
        scl.append(s)
        pos.append(p)
        ok += r < SUCCESS_ROT_DEG and s < SUCCESS_SCALE and p < SUCCESS_POS
    return {
        "n": len(trials),
        "time": float(np.median(times)),
        "time_max": float(np.max(times)),
        "success": ok / len(trials),
        "ok": ok,
        "rot": float(np.median(rot)),
        "pos": float(np.median(pos)),
        "scale": float(np.median(scl)),
    }


def _row(name: str, data: str, m: dict | None, note: str = "") -> str:
    if m is None:
        return f"| {name} | {data} | - | - | - | - | - | - | {note} |"
    return (
        f"| {name} | {data} | {m['time']:.2f} ({m['time_max']:.2f}) | "
        f"{m['success']:.0%} ({m['ok']}/{m['n']}) | {m['rot']:.3f} | {100 * m['pos']:.3f} | "
        f"{100 * m['scale']:.3f} | {m['n']} | {note} |"
    )


# ---------------------------------------------------------------------------------------
# the mouse micro-CT pairs: real CT surfaces, scored by the manual landmarks
# ---------------------------------------------------------------------------------------
def mouse_surface(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(points, faces) of a mouse scan's bone surface at threshold 40 (all components:
    outer and inner cortex, ossicles, specks; ~120k vertices), in the landmarks' frame."""
    import pyvista as pv

    surf = pv.read(MOUSE / f"{name}.nii.gz").contour([40.0]).triangulate().clean()
    return np.asarray(surf.points, dtype=np.float64), surf.faces.reshape(-1, 4)[:, 1:]


def mouse_landmarks(name: str) -> np.ndarray:
    import json

    data = json.loads((MOUSE / f"{name}.mrk.json").read_text())
    return np.array([p["position"] for p in data["markups"][0]["controlPoints"]], dtype=np.float64)


def mouse_table(progress=None, *, quick: bool = False) -> list[str]:
    """Ours against the peers on each mouse pair, in the scanner's pose (the peers' centroid
    start is then close) and at a random pose (seeded): time, failure flag and the mean
    landmark error after the rigid stage alone."""
    lines = [
        "",
        "## Rigid stage on mouse micro-CT surfaces (threshold 40, ~120k vertices each)",
        "",
        "Scored by the 45 manual landmarks (mean error, mm, rigid stage only). 'moved': the "
        "target under a random rotation and shift (seed 0). Times: one run each, seconds.",
        "",
        "| pair | pose | method | time s | flagged failed | landmark err mm |",
        "|---|---|---|---|---|---|",
    ]
    if not (MOUSE / "A_J.nii.gz").exists():
        return lines + [f"| - | - | - | - | - | skipped: {MOUSE} not found |"]
    rng = np.random.default_rng(0)
    for a, b in MOUSE_PAIRS[:1] if quick else MOUSE_PAIRS:
        (ps, fs), (pt, ft) = mouse_surface(a), mouse_surface(b)
        la, lb = mouse_landmarks(a), mouse_landmarks(b)
        R, t = quaternion_to_matrix(rng.normal(size=4)), rng.normal(0.0, 20.0, 3)
        for pose, tgt, truth in (("scanner", pt, lb), ("moved", pt @ R.T + t, lb @ R.T + t)):
            methods = [
                (
                    "atlasseg (ours)",
                    lambda ps=ps, tgt=tgt, fs=fs, ft=ft: register_rigid(ps, tgt, source_faces=fs, target_faces=ft),
                ),
                ("VTK ICP", lambda ps=ps, tgt=tgt: vtk_icp(ps, tgt)),
            ]
            if open3d_status() is None:
                methods.append(("Open3D ICP", lambda ps=ps, tgt=tgt: open3d_icp(ps, tgt)))
            for name, call in methods:
                t0 = time.perf_counter()
                out = call()
                dt = time.perf_counter() - t0
                M = out.matrix if hasattr(out, "matrix") else out
                flagged = str(out.failed) if hasattr(out, "failed") else "-"
                err = float(np.linalg.norm(la @ M[:3, :3].T + M[:3, 3] - truth, axis=1).mean())
                row = f"| {a} -> {b} | {pose} | {name} | {dt:.2f} | {flagged} | {err:.3f} |"
                lines.append(row)
                if progress is not None:
                    progress(row)
    return lines


def run(quick: bool = False, *, progress=None) -> str:
    """Run the comparison and return the table as markdown text.

    ``progress``, if given, is called with each table row as soon as it is measured.
    """
    n_peer = 2 if quick else 20
    n_ours = 4 if quick else 100
    points, part = load_skull()
    lines = [
        ("## Rigid stage (similarity ICP), bodyparts3d skull: 60k-point source vs 120k-point target"),
        "",
        (
            "Random pose per trial: any rotation, scale 0.5-2x, 0.2% noise. Success: rotation "
            "< 1 deg, scale < 1%, centroid < 1% of the diagonal. Times: median (max) seconds "
            f"on {os.cpu_count()} cores. Errors are medians over all trials."
        ),
        "",
        ("| method | data | time s | success | rot err deg | transl err % diag | scale err % | trials | note |"),
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def add(row: str) -> None:
        lines.append(row)
        if progress is not None:
            progress(row)

    peer_trials = make_trials(points, n_peer, seed=1)
    add(_row("atlasseg (ours)", "full skull", measure(ours, peer_trials), "same trials as the peers"))
    add(
        _row(
            "VTK vtkIterativeClosestPointTransform",
            "full skull",
            measure(vtk_icp, peer_trials),
            "similarity, centroid start, 1000 landmarks",
        )
    )
    status = open3d_status()
    if status is None:
        add(
            _row(
                "Open3D registration_icp",
                "full skull",
                measure(open3d_icp, peer_trials),
                "point-to-point with scaling",
            )
        )
    else:
        add(_row("Open3D registration_icp", "full skull", None, status))
    if not quick:
        add(
            _row(
                "atlasseg (ours)",
                "full skull",
                measure(ours, make_trials(points, n_ours, seed=2)),
                "robustness run (target >= 99%)",
            )
        )
        if YAHOO.exists():
            from atlasseg.core.io import read_mesh

            y = read_mesh(YAHOO).points
            add(
                _row(
                    "atlasseg (ours)",
                    "yahoo skull (50k)",
                    measure(ours, make_trials(y, n_ours, seed=3, n_source=len(y), n_target=len(y))),
                    "second skull, all vertices",
                )
            )
        cranium = points[part != -1]
        add(
            _row(
                "atlasseg (ours)",
                "target without mandible",
                measure(ours, make_trials(points, 20, seed=4, target_points=cranium)),
                "partial overlap",
            )
        )
        add(
            _row(
                "atlasseg (ours)",
                "source without mandible",
                measure(ours, make_trials(cranium, 20, seed=5, target_points=points)),
                "partial overlap",
            )
        )
        z = points[:, 2]
        top_cut = points[z < np.quantile(z, 0.8)]
        add(
            _row(
                "atlasseg (ours)",
                "target top 20% cropped",
                measure(ours, make_trials(points, 20, seed=6, target_points=top_cut)),
                "partial overlap",
            )
        )
        deep_cut = points[z < np.quantile(z, 0.6)]
        add(
            _row(
                "atlasseg (ours)",
                "target top 40% cropped",
                measure(ours, make_trials(points, 10, seed=7, target_points=deep_cut)),
                "deep crop: the part-to-whole fallback search",
            )
        )
    lines += mouse_table(progress, quick=quick)
    return "\n".join(lines)


if __name__ == "__main__":
    print(
        run(
            quick="--quick" in sys.argv,
            progress=lambda row: print(row, file=sys.stderr, flush=True),
        )
    )
