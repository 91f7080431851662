"""The run's figures as a clinician reads them: plain names, each with a definition.

:func:`run_figures` turns a finished run into :class:`Figure` rows (name, value, definition);
:func:`format_info` lays them out as the HTML of the Segment panel's info box, each name a
link whose hover shows its definition (``tip:<key>`` in :data:`DEFINITIONS`).
:func:`plain_progress` rewords the pipeline's progress messages for the status line.

"Inliers" is one figure everywhere: the share of the surface that found a counterpart on the
other surface after the rigid alignment, the number the rigid stage's own message ends with
("… 58% inliers") and the info box's *inliers (surface overlap)*. The share of point pairs
the last ICP step kept is a different figure with a different name (*pairs kept by trimming*).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from atlasseg.app.model import review
from atlasseg.core.runs.pipeline import STAGES

#: figure key -> (name, definition)
DEFINITIONS: dict[str, tuple[str, str]] = {
    "atlas": (
        "atlas",
        "The labelled skull the labels come from, and how many surface points it has",
    ),
    "patient": ("patient", "The skull being segmented, and how many surface points it has"),
    "gap_rigid": (
        "surface gap after alignment",
        "Root mean square distance between matched atlas and patient surface points after the "
        "rigid alignment (turn, shift and scale only). Smaller is better.",
    ),
    "scale": (
        "size ratio (patient / atlas)",
        "How much the atlas was scaled to fit the patient: 1.10 means the patient is 10% larger.",
    ),
    "steps": (
        "alignment steps",
        "Iterations of the final rigid alignment; 'did not settle' means it "
        "stopped at the limit before the fit stopped improving.",
    ),
    "inliers": (
        "inliers (surface overlap)",
        "Share of the sampled surface points that have a counterpart on the other surface after the "
        "rigid alignment (the better of atlas→patient and patient→atlas). The same figure as "
        "'inliers' in the rigid stage's status line. Low values: the skulls overlap only in part.",
    ),
    "trimmed": (
        "pairs kept by trimming",
        "Share of the closest-point pairs the last alignment step used; the rest were set aside as "
        "outliers (missing or extra anatomy).",
    ),
    "gap_elastic": (
        "surface gap after warping",
        "The same root mean square gap before → after the elastic warp bent the atlas onto the "
        "patient. Smaller is better.",
    ),
    "controls": (
        "warp control points",
        "Points of the atlas that drive the elastic warp; more points follow finer differences in shape.",
    ),
    "rounds": (
        "warp rounds",
        "The elastic warp is refined in this many rounds, from coarse to fine.",
    ),
    "uncertain": (
        "uncertain vertices",
        "Vertices with " + review.UNCERTAIN_DEFINITION + "; Review can show them in colour.",
    ),
    "far": (
        "far from the warped atlas",
        "Patient vertices farther from the warped atlas than the distance limit chosen for this run "
        "(inner surfaces excepted): no atlas point vouches for them.",
    ),
    "filled": (
        "labelled from neighbours",
        "Vertices whose label was filled in from the labels around them: the far ones, and small "
        "islands of one label inside another.",
    ),
    "confidence": (
        "mean label confidence",
        "Average over the patient's vertices of how sure the label transfer is (0 to 1).",
    ),
    "times": ("time per stage", "Wall time of each stage of the run, in seconds."),
}


@dataclass(frozen=True)
class Figure:
    """One row of the run's figures: ``key`` of :data:`DEFINITIONS`, the shown ``value``."""

    key: str
    value: str

    @property
    def name(self) -> str:
        return DEFINITIONS[self.key][0]

    @property
    def definition(self) -> str:
        return DEFINITIONS[self.key][1]


def surface_overlap(rigid: dict) -> float | None:
    """The rigid stage's inlier share (``pose_inliers``, best direction), or None."""
    got = rigid.get("pose_inliers")
    return float(max(got)) if got else None


def _rigid_rows(r: dict, unit: str) -> list[Figure]:
    nan = float("nan")
    rows = [
        Figure("gap_rigid", f"{r.get('rms', nan):.3g}{unit}"),
        Figure("scale", f"{r.get('scale', nan):.3f}"),
        Figure(
            "steps",
            f"{r.get('iterations', '?')}" + ("" if r.get("converged", True) else " (did not settle)"),
        ),
    ]
    overlap = surface_overlap(r)
    if overlap is not None:
        rows.append(Figure("inliers", f"{overlap:.0%}"))
    rows.append(Figure("trimmed", f"{r.get('inlier_fraction', nan):.0%}"))
    return rows


def run_figures(run, threshold: float = 0.3, units: str = "") -> list[Figure]:
    """The figures of ``run`` (an ``app.segment.controller.Run``); ``units`` of the patient's
    coordinates ("mm", or "" when unknown); uncertain: confidence below ``threshold``."""
    res = run.result
    unit = f" {units}" if units else ""
    nan = float("nan")
    rows = [
        Figure("atlas", f"{run.atlas_name} ({run.atlas.n_points:,} points)"),
        Figure("patient", f"{run.patient_name} ({run.patient.n_points:,} points)"),
    ]
    rows += _rigid_rows(res.rigid.to_dict(), unit)
    if res.elastic is not None:
        e = res.elastic.to_dict()
        rows += [
            Figure(
                "gap_elastic",
                f"{e.get('rms_before', nan):.3g} → {e.get('rms_after', nan):.3g}{unit}",
            ),
            Figure("controls", f"{e.get('n_control', '?')}"),
            Figure("rounds", f"{e.get('rounds', '?')}"),
        ]
    tr = res.transfer.to_dict()
    conf = res.mesh.point_data.get("confidence")
    if conf is not None:
        rows.append(Figure("uncertain", review.uncertain_text(conf, threshold)))
    rows += [
        Figure("far", f"{tr.get('n_uncertain', 0):,} vertices"),
        Figure("filled", f"{tr.get('n_filled', 0):,} vertices"),
        Figure("confidence", f"{tr.get('mean_confidence', nan):.2f}"),
    ]
    t = res.timings
    times = " · ".join(f"{s} {t[s]:.1f} s" for s in STAGES if s in t)
    rows.append(Figure("times", times + (f" · total {t['total']:.1f} s" if "total" in t else "")))
    return rows


def format_info(run, threshold: float = 0.3, units: str = "") -> str:
    """HTML of :func:`run_figures`: each name a ``tip:<key>`` link (hover: the definition),
    the warnings below; a hint when there is no run yet."""
    if run is None:
        return "<i>No run yet. Choose the atlas and the patient and press Run.</i>"
    rows = run_figures(run, threshold, units)
    body = "".join(
        f"<tr><td><a href='tip:{f.key}' style='color:palette(text); text-decoration:none'>"
        f"<b>{f.name}</b></a></td><td>{f.value}</td></tr>"
        for f in rows
    )
    r = run.result.rigid.to_dict()
    if r.get("failed"):
        why = r.get("message", "failed")
        body += f"<tr><td><b>alignment</b></td><td><span style='color:#e06060'>{why}</span></td></tr>"
    warn = "".join(f"<li>{w}</li>" for w in run.result.warnings)
    return f"<table cellspacing=2>{body}</table>" + (f"<ul style='color:#c08020'>{warn}</ul>" if warn else "")


_DROP = re.compile(r",\s*(?:cutoff|smoothing)\s+[-+0-9.e]+")


def plain_progress(message: str) -> str:
    """A progress message for the status line, without the fitting internals (the distance
    cutoff and smoothing of each warp iteration)."""
    return _DROP.sub("", message)
