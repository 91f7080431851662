"""Landmarks on real skulls: ours against ALPACA's released figures on the 5 mouse strains.

Data: ``../shared/data/mouse-ct`` (micro-CT of 5 inbred strains with 45 manual cranial
landmarks each; see its SOURCE.md). Each scan's bone surface is extracted at the bone
threshold (40, uint8) in the scan's LPS millimetres (:mod:`atlasseg.core.volumes.surface`,
flying edges with the exact affine), keeping the cranium (components of at least 30 % of the
bone voxels: the hemimandibles go) and decimated to ``N_POINTS`` vertices. The landmark files
are LPS mm, so they sit on these surfaces as read (mean distance about 0.05-0.09 mm, half a
voxel) with no transform.

Rows
----
* **single template**: A_J (surface + its manual landmarks as the atlas) onto each other
  strain with ``atlasseg segment``'s pipeline and landmark transfer (same triangle, same
  barycentric weights on the warped atlas, the local refinement
  :func:`atlasseg.core.landmarks.refine_landmarks`, then closest point on the patient).
  Error = mean distance to that strain's manual landmarks (mm); the same registration
  without the refinement is beside it ("unrefined"), with the refinement's time. ALPACA's
  figures on the same pairs (A/J template, from the authors' released predictions) are
  beside ours. The refinement's parameters were chosen on A_J -> C57BL6_J and A_J -> DBA_2J;
  CAST_EIJ and FVB_NJ are held out.
* **leave-one-out multi-atlas**: the other 4 strains (each with its own manual landmarks)
  fused onto the fifth (:func:`atlasseg.core.runs.fusion.segment_multi`; each atlas's landmarks
  refined before the fusion). ``--no-refine`` runs this table without the refinement too.

Times are wall-clock per pair (registration + transfer, not the surface extraction) on the
machine at hand; run ``python -m benchmarks.bench_landmarks``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common import table

SHARED = Path(os.environ.get("ATLASSEG_SHARED", ROOT.parent / "shared")) / "data"
MOUSE = SHARED / "mouse-ct"
STRAINS = ("A_J", "C57BL6_J", "DBA_2J", "CAST_EIJ", "FVB_NJ")
TEMPLATE = "A_J"
#: ALPACA (A/J template) mean landmark error per strain, mm (SOURCE.md, from the released predictions)
ALPACA = {"C57BL6_J": 0.42, "DBA_2J": 0.41, "CAST_EIJ": 0.32, "FVB_NJ": 0.32}
ALPACA_SECONDS = 120.0
#: strains not used to choose the refinement's parameters (A_J -> C57BL6_J and -> DBA_2J were)
HELD_OUT = ("CAST_EIJ", "FVB_NJ")
N_POINTS = 30_000
THRESHOLD = 40.0


def load_strain(name: str, n_points: int = N_POINTS):
    """(surface mesh labelled 1 = cranium, manual LandmarkSet) of one strain."""
    from atlasseg.core.io.markups import read_landmarks
    from atlasseg.core.mesh import Label, LabelledMesh, LabelTable
    from atlasseg.core.volumes.surface import SurfaceParams, read_scan_surface

    _, surf = read_scan_surface(
        MOUSE / f"{name}.nii.gz",
        params=SurfaceParams(threshold=THRESHOLD, min_component_fraction=0.3, target_points=n_points),
    )
    m = surf.mesh
    table_ = LabelTable((Label(1, "cranium", (220, 210, 190)),))
    return LabelledMesh(m.points, m.faces, np.ones(m.n_points, np.int32), table_), read_landmarks(
        MOUSE / f"{name}.mrk.json"
    )


def single_template(data, params=None):
    """Rows (strain, ours mean, median, max, seconds, unrefined mean, refinement seconds) for
    A_J onto each other strain."""
    from atlasseg.core.landmarks import (
        NO_REFINE,
        attach_landmarks,
        evaluate_landmarks,
        transfer_landmarks,
    )
    from atlasseg.core.runs.pipeline import segment

    atlas, lm = data[TEMPLATE]
    anchors = attach_landmarks(atlas.points, atlas.faces, lm)
    rows = []
    for name in STRAINS:
        if name == TEMPLATE:
            continue
        patient, truth = data[name]
        t0 = time.perf_counter()
        result = segment(atlas, patient, params)
        t1 = time.perf_counter()
        out = transfer_landmarks(
            anchors,
            result.stages["labels"].atlas_points,
            atlas.faces,
            patient.points,
            patient.faces,
        )
        seconds = time.perf_counter() - t0
        t_refine = time.perf_counter() - t1
        plain = transfer_landmarks(
            anchors,
            result.stages["labels"].atlas_points,
            atlas.faces,
            patient.points,
            patient.faces,
            refine=NO_REFINE,
        )
        ev = evaluate_landmarks(out.landmarks, truth)
        rows.append(
            (
                name,
                ev.mean,
                ev.median,
                ev.max,
                seconds,
                evaluate_landmarks(plain.landmarks, truth).mean,
                t_refine,
            )
        )
    return rows


def leave_one_out(data, params=None, workers: int = 1, refine: bool = True):
    """Rows (strain, fused mean, median, max, mean spread, seconds, dropped) for 4 -> 1."""
    from dataclasses import replace

    from atlasseg.core.landmarks import NO_REFINE, attach_landmarks, evaluate_landmarks
    from atlasseg.core.runs.fusion import FusionParams, segment_multi
    from atlasseg.core.runs.params import SegmentParams

    rows = []
    for target in STRAINS:
        patient, truth = data[target]
        atlases = [
            (n, data[n][0], attach_landmarks(data[n][0].points, data[n][0].faces, data[n][1]))
            for n in STRAINS
            if n != target
        ]
        t0 = time.perf_counter()
        run_params = params or SegmentParams()
        if not refine:
            run_params = replace(run_params, landmarks=NO_REFINE)
        result = segment_multi(atlases, patient, run_params, FusionParams(workers=workers))
        seconds = time.perf_counter() - t0
        ev = evaluate_landmarks(result.landmarks.landmarks, truth)
        rows.append(
            (
                target,
                ev.mean,
                ev.median,
                ev.max,
                float(result.landmarks.spread.mean()),
                seconds,
                ",".join(result.fusion.dropped) or "-",
            )
        )
    return rows


def _loo_table(loo) -> str:
    rows = [(n, f"{m:.3f}", f"{md:.3f}", f"{mx:.2f}", f"{sp:.3f}", f"{s:.1f}", d) for n, m, md, mx, sp, s, d in loo]
    rows.append(
        (
            "mean of 5",
            f"{np.mean([r[1] for r in loo]):.3f}",
            "",
            "",
            "",
            f"{np.mean([r[5] for r in loo]):.1f}",
            "",
        )
    )
    return table(["target", "fused mean", "median", "max", "mean spread", "s (4 atlases)", "dropped"], rows)


def run(quick: bool = False, no_refine: bool = False) -> str:
    if not MOUSE.is_dir():
        return f"(skipped: {MOUSE} not found; set ATLASSEG_SHARED)"
    t0 = time.perf_counter()
    data = {name: load_strain(name) for name in STRAINS}
    t_load = time.perf_counter() - t0
    out = [
        f"surfaces: {N_POINTS} vertices each at threshold {THRESHOLD:g}, extracted in {t_load:.1f} s "
        f"for 5 scans; os.getloadavg() = {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
        "",
    ]
    single = single_template(data)
    rows = [
        (
            n + (" (held out)" if n in HELD_OUT else ""),
            f"{m:.3f}",
            f"{md:.3f}",
            f"{mx:.2f}",
            f"{s:.1f}",
            f"{u:.3f}",
            f"{tr:.2f}",
            f"{ALPACA[n]:.2f}",
            f"~{ALPACA_SECONDS:.0f}",
        )
        for n, m, md, mx, s, u, tr in single
    ]
    mean = float(np.mean([r[1] for r in single]))
    rows.append(
        (
            "mean of 4",
            f"{mean:.3f}",
            "",
            "",
            f"{np.mean([r[4] for r in single]):.1f}",
            f"{np.mean([r[5] for r in single]):.3f}",
            f"{np.mean([r[6] for r in single]):.2f}",
            f"{np.mean(list(ALPACA.values())):.3f}",
            f"~{ALPACA_SECONDS:.0f}",
        )
    )
    out.append("single template A_J -> strain (45 landmarks, mm)")
    out.append(
        table(
            [
                "strain",
                "ours mean",
                "median",
                "max",
                "ours s/pair",
                "unrefined mean",
                "refine s",
                "ALPACA mean",
                "ALPACA s/pair",
            ],
            rows,
        )
    )
    if not quick:
        out.append("")
        out.append("leave-one-out multi-atlas: the other 4 strains fused onto each (mm)")
        out.append(_loo_table(leave_one_out(data)))
        if no_refine:
            out.append("")
            out.append("the same without the local refinement")
            out.append(_loo_table(leave_one_out(data, refine=False)))
    return "\n".join(out)


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv, no_refine="--no-refine" in sys.argv))
