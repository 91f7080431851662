"""Whole pipeline: atlasseg against the ALPACA recipe (Open3D FPFH + RANSAC, ICP with scale, CPD).

The peer is SlicerMorph ALPACA's recipe, step by step, as far as its libraries give it:

1. both meshes as point clouds, down-sampled on a voxel grid (ALPACA's point density), the
   atlas scaled to the patient's size (ratio of RMS radii, as ALPACA's "scale" option);
2. **global start**: FPFH features (Open3D) and RANSAC on feature matches
   (``registration_ransac_based_on_feature_matching``, edge-length and distance checkers);
3. **ICP with scale** (Open3D point-to-point, ``with_scaling=True``) from that start;
4. **CPD, deformable** (pycpd ``DeformableRegistration``, alpha = beta = 2 as ALPACA's
   defaults) on at most 1,500 points per cloud (1,000 in the quick run; CPD's solve is
   O(M^3) per iteration);
5. every atlas vertex goes through the same rigid + CPD warp (pycpd evaluates its Gaussian
   field at any point) and each patient vertex takes its nearest warped atlas vertex's label.

Both methods see the same synthetic cases (validation tool: new tessellation, smooth
deformation, noise, any rotation, scale 0.7-1.4x), scored against the known truth, in the
same run. Times are wall seconds in this process (the meshes are in memory for both).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from benchmarks.common import atlas, table

CPD_POINTS = 1500  # run(quick=True): 1000


def _o3d():
    from benchmarks.bench_icp import _import_open3d

    return _import_open3d()


def _cloud(o3d, points, voxel):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    )
    return pc, fpfh


def _cpd_warp(cpd, y: np.ndarray, chunk: int = 4000) -> np.ndarray:
    """CPD's displacement field ``G(y, Y) W`` at any points ``y`` (older pycpd only warps
    its own points)."""
    out = np.empty_like(y)
    two_b2 = 2.0 * cpd.beta**2
    for i in range(0, len(y), chunk):
        d2 = ((y[i : i + chunk, None, :] - cpd.Y[None, :, :]) ** 2).sum(-1)
        out[i : i + chunk] = y[i : i + chunk] + np.exp(-d2 / two_b2) @ cpd.W
    return out


def alpaca_recipe(atl, patient_points, *, seed=0, cpd_points=CPD_POINTS):
    """(rigid-only labels, labels after CPD) of the patient by the ALPACA recipe."""
    o3d = _o3d()
    from pycpd import DeformableRegistration

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    src, tgt = atl.points, patient_points
    sc, tc = src.mean(0), tgt.mean(0)
    s_rad = np.sqrt(((src - sc) ** 2).sum(1).mean())
    t_rad = np.sqrt(((tgt - tc) ** 2).sum(1).mean())
    src_s = (src - sc) * (t_rad / s_rad) + tc  # scaled to the patient's size
    voxel = 0.04 * t_rad
    s_pc, s_f = _cloud(o3d, src_s, voxel)
    t_pc, t_f = _cloud(o3d, tgt, voxel)
    dist = 1.5 * voxel
    ransac = reg.registration_ransac_based_on_feature_matching(
        s_pc,
        t_pc,
        s_f,
        t_f,
        True,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(dist),
        ],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    icp = reg.registration_icp(
        s_pc,
        t_pc,
        2.0 * voxel,
        ransac.transformation,
        reg.TransformationEstimationPointToPoint(with_scaling=True),
        reg.ICPConvergenceCriteria(max_iteration=100),
    )
    m = np.asarray(icp.transformation)
    rigid_all = src_s @ m[:3, :3].T + m[:3, 3]
    rng = np.random.default_rng(seed)
    s_pts = np.asarray(s_pc.points) @ m[:3, :3].T + m[:3, 3]
    t_pts = np.asarray(t_pc.points)
    s_pts = s_pts[rng.choice(len(s_pts), min(cpd_points, len(s_pts)), replace=False)]
    t_pts = t_pts[rng.choice(len(t_pts), min(cpd_points, len(t_pts)), replace=False)]
    # CPD on unit-size clouds (as ALPACA normalises), then back
    c, r = t_pts.mean(0), t_rad
    cpd = DeformableRegistration(
        X=(t_pts - c) / r,
        Y=(s_pts - c) / r,
        alpha=2.0,
        beta=2.0,
        max_iterations=100,
        tolerance=1e-5,
    )
    cpd.register()
    warped = _cpd_warp(cpd, (rigid_all - c) / r) * r + c
    i_r = cKDTree(rigid_all).query(tgt, workers=-1)[1]
    i_w = cKDTree(warped).query(tgt, workers=-1)[1]
    return atl.labels[i_r], atl.labels[i_w]


def run(quick: bool = False) -> str:
    from atlasseg.core.runs.params import SegmentParams, paper_params
    from atlasseg.core.runs.pipeline import segment
    from atlasseg.core.runs.validate import CaseSpec, make_case

    atl = atlas()
    n_cases = 2 if quick else 5
    specs = [CaseSpec(seed=100 + i, deform=0.1, scale_range=(0.7, 1.4)) for i in range(n_cases)]
    cases = [make_case(atl, s) for s in specs]
    rows = []
    methods = {"atlasseg default": SegmentParams(), "atlasseg paper preset": paper_params()}
    ours_t = None
    for name, params in methods.items():
        acc, t = [], []
        for case in cases:
            t0 = time.perf_counter()
            res = segment(atl, case.patient, params)
            t.append(time.perf_counter() - t0)
            acc.append(np.mean(res.mesh.labels == case.truth))
        ours_t = ours_t or float(np.mean(t))
        rows.append(
            [
                name,
                f"{np.mean(t):.2f}",
                f"{np.mean(acc):.4f}",
                f"{np.min(acc):.4f}",
                f"{np.mean(t) / ours_t:.2f}x",
            ]
        )
    try:
        _o3d()
        import pycpd  # noqa: F401
    except (ImportError, OSError) as exc:
        rows.append(
            [
                "ALPACA recipe",
                f"not installed ({type(exc).__name__}); pip install 'atlasseg[bench]'",
                "",
                "",
                "",
            ]
        )
    else:
        acc_r, acc_w, t = [], [], []
        for i, case in enumerate(cases):
            t0 = time.perf_counter()
            lab_r, lab_w = alpaca_recipe(atl, case.patient.points, seed=i, cpd_points=1000 if quick else CPD_POINTS)
            t.append(time.perf_counter() - t0)
            acc_r.append(np.mean(lab_r == case.truth))
            acc_w.append(np.mean(lab_w == case.truth))
        rows.append(
            [
                "ALPACA recipe: FPFH+RANSAC, ICP with scale",
                "-",
                f"{np.mean(acc_r):.4f}",
                f"{np.min(acc_r):.4f}",
                "-",
            ]
        )
        rows.append(
            [
                "ALPACA recipe: ... + CPD deformable",
                f"{np.mean(t):.2f}",
                f"{np.mean(acc_w):.4f}",
                f"{np.min(acc_w):.4f}",
                f"{np.mean(t) / ours_t:.2f}x",
            ]
        )
    ideal = np.mean([np.mean(c.ideal == c.truth) for c in cases])
    rows.append(["ideal registration (ceiling)", "-", f"{ideal:.4f}", "-", "-"])
    head = (
        f"{n_cases} synthetic cases from the bundled atlas ({atl.n_points} vertices), patients "
        f"~{cases[0].patient.n_points} vertices, deformation 0.10 of RMS radius, any rotation, "
        f"scale 0.7-1.4x; both methods in the same run\n\n"
    )
    return head + table(["method", "time s", "accuracy", "min accuracy", "time vs ours"], rows)


if __name__ == "__main__":
    print(run())
