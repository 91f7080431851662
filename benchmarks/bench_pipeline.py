"""Whole pipeline: atlasseg (default and paper presets) against a CPD recipe (pycpd).

The peer follows SlicerMorph ALPACA's recipe as far as pycpd allows: rigid CPD with scale,
then deformable CPD, then nearest-point label transfer. pycpd has no global start (ALPACA
adds FPFH + RANSAC before CPD), so from an arbitrary rotation it usually lands in a wrong
local optimum: its rows measure the recipe without that step. CPD is O(N*M) in memory, so it runs
on down-sampled clouds (as ALPACA does); its labels come from the down-sampled atlas points.
All methods see the same synthetic cases (validation tool: new tessellation, smooth
deformation, noise, random pose and scale), scored against the known truth.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from benchmarks.common import atlas, table


def _cpd_recipe(atl, patient_points, n_samples=1500, seed=0):
    from pycpd import DeformableRegistration, RigidRegistration

    rng = np.random.default_rng(seed)
    src_idx = rng.choice(atl.n_points, size=min(n_samples, atl.n_points), replace=False)
    tgt_idx = rng.choice(len(patient_points), size=min(n_samples, len(patient_points)), replace=False)
    src = atl.points[src_idx]
    tgt = patient_points[tgt_idx]
    # normalise both clouds (ALPACA scales to unit size before CPD)
    sc, ss = src.mean(0), np.sqrt(((src - src.mean(0)) ** 2).sum(1).mean())
    tc, ts = tgt.mean(0), np.sqrt(((tgt - tgt.mean(0)) ** 2).sum(1).mean())
    src_n, tgt_n = (src - sc) / ss, (tgt - tc) / ts
    rigid = RigidRegistration(X=tgt_n, Y=src_n, max_iterations=100, tolerance=1e-5)
    moved, _ = rigid.register()
    rigid_pts = moved * ts + tc
    deform = DeformableRegistration(X=tgt_n, Y=moved, alpha=2.0, beta=2.0, max_iterations=100, tolerance=1e-5)
    warped, _ = deform.register()
    warped = warped * ts + tc
    labels = atl.labels[src_idx]
    _, i_r = cKDTree(rigid_pts).query(patient_points)
    _, i_w = cKDTree(warped).query(patient_points)
    return labels[i_r], labels[i_w]


def run(quick: bool = False) -> str:
    from atlasseg.core.params import SegmentParams, paper_params
    from atlasseg.core.pipeline import segment
    from atlasseg.core.validate import CaseSpec, make_case

    atl = atlas()
    n_cases = 2 if quick else 5
    specs = [CaseSpec(seed=100 + i, deform=0.1, scale_range=(0.7, 1.4)) for i in range(n_cases)]
    cases = [make_case(atl, s) for s in specs]
    rows = []
    methods = {"atlasseg default": SegmentParams(), "atlasseg paper preset": paper_params()}
    for name, params in methods.items():
        acc, t = [], []
        for case in cases:
            t0 = time.perf_counter()
            res = segment(atl, case.patient, params)
            t.append(time.perf_counter() - t0)
            acc.append(np.mean(res.mesh.labels == case.truth))
        ours_t = float(rows[0][1]) if rows else float(np.mean(t))
        rows.append([name, f"{np.mean(t):.2f}", f"{np.mean(acc):.4f}", f"{np.min(acc):.4f}",
                     f"{np.mean(t) / ours_t:.2f}x"])
    ours_t = float(rows[0][1])
    try:
        import pycpd  # noqa: F401

        acc_r, acc_w, t = [], [], []
        for case in cases:
            t0 = time.perf_counter()
            lab_r, lab_w = _cpd_recipe(atl, case.patient.points, n_samples=1000 if quick else 1500)
            t.append(time.perf_counter() - t0)
            acc_r.append(np.mean(lab_r == case.truth))
            acc_w.append(np.mean(lab_w == case.truth))
        rows.append(["pycpd rigid (ALPACA-like)", f"{np.mean(t):.2f}", f"{np.mean(acc_r):.4f}",
                     f"{np.min(acc_r):.4f}", "-"])
        rows.append(["pycpd rigid+deformable", f"{np.mean(t):.2f}", f"{np.mean(acc_w):.4f}",
                     f"{np.min(acc_w):.4f}", f"{np.mean(t) / ours_t:.1f}x"])
    except ImportError:
        rows.append(["pycpd", "not installed (pip install pycpd)", "", "", ""])
    ideal = np.mean([np.mean(c.ideal == c.truth) for c in cases])
    rows.append(["ideal registration (ceiling)", "-", f"{ideal:.4f}", "-", "-"])
    head = (f"{n_cases} synthetic cases from the bundled atlas ({atl.n_points} vertices), patients "
            f"~{cases[0].patient.n_points} vertices, deformation 0.10 of RMS radius, any rotation, "
            f"scale 0.7-1.4x\n\n")
    return head + table(["method", "time s", "accuracy", "min accuracy", "time vs ours"], rows)


if __name__ == "__main__":
    print(run())
