"""Review computations for a segmentation result (Qt-free; the panels only call these).

Colour maps for the confidence and distance views, the uncertain-vertex mask, per-label
statistics, the focus box of a label and the comparison with a ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from atlasseg.core.graph import vertex_areas
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.runs.evaluate import Evaluation, evaluate_meshes

#: viridis at 9 stops (perceptually uniform, colour-blind safe)
VIRIDIS = np.array(
    [
        [68, 1, 84],
        [71, 44, 122],
        [59, 81, 139],
        [44, 113, 142],
        [33, 144, 141],
        [39, 173, 129],
        [92, 200, 99],
        [170, 220, 50],
        [253, 231, 37],
    ],
    dtype=float,
)
#: magma-like ramp for distances (dark = near, bright = far)
INFERNO = np.array(
    [
        [0, 0, 4],
        [40, 11, 84],
        [101, 21, 110],
        [159, 42, 99],
        [212, 72, 66],
        [245, 125, 21],
        [250, 193, 39],
        [252, 255, 164],
    ],
    dtype=float,
)
CMAPS = {"viridis": VIRIDIS, "inferno": INFERNO}
HIGHLIGHT = (255, 40, 200)  # magenta: uncertain / wrong / focused
DIM = (90, 90, 95)

COLOR_MODES = ("labels", "confidence", "distance", "uncertain", "wrong")
MODE_TITLES = {
    "labels": "Labels",
    "confidence": "Confidence",
    "distance": "Distance to warped atlas",
    "uncertain": "Uncertain vertices",
    "wrong": "Wrong vertices (vs. truth)",
}


def ramp(name: str, n: int = 256) -> np.ndarray:
    """(n, 3) uint8 samples of colour map ``name``."""
    stops = CMAPS[name]
    x = np.linspace(0, len(stops) - 1, n)
    lo = np.floor(x).astype(int).clip(0, len(stops) - 2)
    t = (x - lo)[:, None]
    return np.round(stops[lo] * (1 - t) + stops[lo + 1] * t).astype(np.uint8)


def scalar_rgba(values: np.ndarray, vmin: float, vmax: float, cmap: str = "viridis") -> np.ndarray:
    """(n, 4) uint8 colours of ``values`` on ``cmap`` between ``vmin`` and ``vmax``."""
    lut = ramp(cmap)
    span = max(float(vmax) - float(vmin), 1e-12)
    v = np.nan_to_num(np.asarray(values, dtype=float), nan=float(vmin))
    idx = np.clip(((v - vmin) / span * (len(lut) - 1)).round().astype(int), 0, len(lut) - 1)
    out = np.full((len(v), 4), 255, dtype=np.uint8)
    out[:, :3] = lut[idx]
    return out


def label_rgba(mesh: LabelledMesh, labels: np.ndarray | None = None) -> np.ndarray:
    """(n, 4) uint8 colours of ``labels`` (default: the mesh's) from the mesh's table."""
    labels = mesh.labels if labels is None else np.asarray(labels)
    lut = mesh.table.color_lut()
    if labels.size and labels.max() >= len(lut):
        lut = np.vstack([lut, np.full((int(labels.max()) + 1 - len(lut), 3), 200, dtype=np.uint8)])
    out = np.full((len(labels), 4), 255, dtype=np.uint8)
    out[:, :3] = lut[labels]
    return out


def highlight_rgba(base: np.ndarray, mask: np.ndarray, *, dim: bool = True) -> np.ndarray:
    """``base`` colours with ``mask`` vertices in the highlight colour (the rest dimmed)."""
    out = np.array(base, dtype=np.uint8, copy=True)
    if dim:
        out[:, :3] = (0.35 * out[:, :3] + 0.65 * np.array(DIM)).astype(np.uint8)
    out[np.asarray(mask, dtype=bool), :3] = HIGHLIGHT
    return out


def uncertain_mask(confidence: np.ndarray, threshold: float) -> np.ndarray:
    """(n,) bool: vertices whose label confidence is below ``threshold``."""
    return np.asarray(confidence, dtype=float) < float(threshold)


#: the one definition of "uncertain" shown in the run info and in Review
UNCERTAIN_DEFINITION = "label confidence below the threshold (Review ▸ uncertain below)"


def uncertain_text(confidence: np.ndarray, threshold: float) -> str:
    """``"N vertices (p %) with confidence < t"``: the same words wherever uncertainty is shown."""
    conf = np.asarray(confidence, dtype=float)
    n = int(uncertain_mask(conf, threshold).sum())
    return f"{n} vertices ({n / max(len(conf), 1):.1%}) with confidence < {float(threshold):.2f}"


@dataclass(frozen=True)
class LabelRow:
    id: int
    name: str
    color: tuple[int, int, int]
    vertices: int
    area: float
    dice: float | None = None


def label_rows(
    mesh: LabelledMesh,
    labels: np.ndarray,
    evaluation: Evaluation | None = None,
    areas: np.ndarray | None = None,
) -> list[LabelRow]:
    """One row per label present in ``labels`` or in the table (unlabelled 0 first if any)."""
    labels = np.asarray(labels)
    if areas is None:
        areas = vertex_areas(mesh.points, mesh.faces)
    size = max(int(labels.max(initial=0)), int(mesh.table.next_id())) + 1
    counts = np.bincount(labels, minlength=size)
    area = np.bincount(labels, weights=areas, minlength=size)
    rows = []
    ids = ([0] if counts[0] else []) + [int(i) for i in mesh.table.ids]
    for lid in ids:
        lab = mesh.table.get(lid)
        dice = evaluation.dice.get(lid) if evaluation is not None and lid else None
        rows.append(
            LabelRow(
                lid,
                lab.name if lab else ("unlabelled" if lid == 0 else f"label {lid}"),
                tuple(lab.color) if lab else (200, 200, 200),
                int(counts[lid]),
                float(area[lid]),
                dice,
            )
        )
    return rows


def focus_bounds(points: np.ndarray, mask: np.ndarray, pad: float = 0.15) -> tuple[float, ...] | None:
    """(xmin, xmax, ymin, ymax, zmin, zmax) around the masked points, padded; None if empty."""
    sel = np.asarray(points)[np.asarray(mask, dtype=bool)]
    if not len(sel):
        return None
    lo, hi = sel.min(axis=0), sel.max(axis=0)
    d = np.maximum(hi - lo, 1e-6) * pad + 1e-6
    lo, hi = lo - d, hi + d
    return (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])


def compare(result: LabelledMesh, truth: LabelledMesh) -> Evaluation:
    """Accuracy, per-label Dice and the wrong-vertex mask of ``result`` against ``truth``."""
    return evaluate_meshes(result, truth)
