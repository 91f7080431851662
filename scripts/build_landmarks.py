"""Derive the default landmark set of the bundled atlas from its bone labels.

Nothing is placed by hand: each landmark is a rule on the labels of
``resources/skull_atlas.vtp`` (frame: LPS, x to the patient's left, y posterior, z superior).

The rule
--------
For a landmark with the bone set ``S`` and the outward direction ``u``:

1. ``d_S(v) = max over bones B in S of (distance from vertex v to the nearest vertex of B)``:
   how close ``v`` is to *all* bones of ``S`` at once. Where three bones meet, ``d_S`` falls
   to about one edge length; along a suture between two bones, ``d_{A,B}`` is small on the
   whole suture line.
2. Candidates are the vertices of the bones in ``S`` with ``d_S <= 2 h`` (``h``: the atlas's
   median edge length), or, if none, those within ``2 h`` of the smallest ``d_S``.
3. The junction (or suture) shows on the outer and on the inner (endocranial, orbital,
   nasal) surface of the bone shell: the candidate farthest along ``u`` is kept, and the
   landmark is the mean of the candidates within ``2 h`` of it, put back on the surface by
   closest point.

The table :data:`LANDMARKS` lists each point's bones and direction; the same rules are written
into each control point's description and into ``resources/LANDMARKS.md``.

Usage: ``python scripts/build_landmarks.py [ATLAS] [-o resources/skull_atlas.mrk.json]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

L, R = +1.0, -1.0  # LPS: +x is the patient's left

#: (label, bones, outward direction (x, y, z) in LPS, description of the anatomy)
LANDMARKS: list[tuple[str, tuple[str, ...], tuple[float, float, float], str]] = [
    (
        "bregma",
        ("frontal bone", "left parietal bone", "right parietal bone"),
        (0, 0, 1),
        "coronal suture meets the sagittal suture on the midline",
    ),
    (
        "lambda",
        ("occipital bone", "left parietal bone", "right parietal bone"),
        (0, 1, 1),
        "lambdoid suture meets the sagittal suture on the midline",
    ),
    (
        "nasion",
        ("frontal bone", "left nasal bone", "right nasal bone"),
        (0, -1, 0),
        "frontonasal suture crosses the midline (internasal suture)",
    ),
    (
        "prosthion",
        ("left maxilla", "right maxilla", "upper teeth"),
        (0, -1, -1),
        "intermaxillary suture meets the upper alveolar margin at the front",
    ),
    (
        "pterion_L",
        ("frontal bone", "left parietal bone", "sphenoid bone", "left temporal bone"),
        (L, 0, 0),
        "left frontal, parietal, sphenoid (greater wing) and temporal bones meet",
    ),
    (
        "pterion_R",
        ("frontal bone", "right parietal bone", "sphenoid bone", "right temporal bone"),
        (R, 0, 0),
        "right frontal, parietal, sphenoid (greater wing) and temporal bones meet",
    ),
    (
        "asterion_L",
        ("occipital bone", "left parietal bone", "left temporal bone"),
        (L, 0, 0),
        "left lambdoid, parietomastoid and occipitomastoid sutures meet",
    ),
    (
        "asterion_R",
        ("occipital bone", "right parietal bone", "right temporal bone"),
        (R, 0, 0),
        "right lambdoid, parietomastoid and occipitomastoid sutures meet",
    ),
    (
        "frontozygomatic_L",
        ("frontal bone", "left zygomatic bone"),
        (L, 0, 0),
        "most lateral point of the left frontozygomatic suture",
    ),
    (
        "frontozygomatic_R",
        ("frontal bone", "right zygomatic bone"),
        (R, 0, 0),
        "most lateral point of the right frontozygomatic suture",
    ),
    (
        "nasomaxillofrontal_L",
        ("frontal bone", "left nasal bone", "left maxilla"),
        (0, -1, 0),
        "left frontal, nasal and maxilla meet (upper end of the nasomaxillary suture)",
    ),
    (
        "nasomaxillofrontal_R",
        ("frontal bone", "right nasal bone", "right maxilla"),
        (0, -1, 0),
        "right frontal, nasal and maxilla meet (upper end of the nasomaxillary suture)",
    ),
    (
        "dacryon_L",
        ("frontal bone", "left lacrimal bone", "left maxilla"),
        (0, -1, 0),
        "left frontal, lacrimal and maxilla meet on the medial orbital wall",
    ),
    (
        "dacryon_R",
        ("frontal bone", "right lacrimal bone", "right maxilla"),
        (0, -1, 0),
        "right frontal, lacrimal and maxilla meet on the medial orbital wall",
    ),
    (
        "zygomaxillare_L",
        ("left zygomatic bone", "left maxilla"),
        (0, 0, -1),
        "lowest point of the left zygomaticomaxillary suture",
    ),
    (
        "zygomaxillare_R",
        ("right zygomatic bone", "right maxilla"),
        (0, 0, -1),
        "lowest point of the right zygomaticomaxillary suture",
    ),
]


def rule_text(bones, direction) -> str:
    axis = {
        (0, 0, 1): "superior",
        (0, 1, 1): "posterior-superior",
        (0, -1, 0): "anterior",
        (0, -1, -1): "anterior-inferior",
        (L, 0, 0): "left-lateral",
        (R, 0, 0): "right-lateral",
        (0, 0, -1): "inferior",
    }[tuple(direction)]
    return f"closest to all of {{{', '.join(bones)}}}; outermost {axis}"


def derive(points: np.ndarray, faces: np.ndarray, labels: np.ndarray, table) -> list[tuple[str, np.ndarray, str]]:
    """Each landmark of :data:`LANDMARKS` on the mesh: ``[(label, (3,) point, description)]``."""
    from atlasseg.core.geometry import median_edge_length
    from atlasseg.core.landmarks import closest_on_surface

    h = median_edge_length(points, faces)
    ids = {lab.name.lower().replace("_", " "): lab.id for lab in table}
    trees: dict[str, cKDTree] = {}
    out = []
    for name, bones, direction, anatomy in LANDMARKS:
        missing = [b for b in bones if b not in ids or not np.any(labels == ids[b])]
        if missing:
            raise SystemExit(f"build_landmarks: the atlas has no {', '.join(missing)} (needed by {name})")
        for b in bones:
            if b not in trees:
                trees[b] = cKDTree(points[labels == ids[b]])
        member = np.isin(labels, [ids[b] for b in bones])
        cand_pts = points[member]
        d = np.max([trees[b].query(cand_pts)[0] for b in bones], axis=0)
        cand = d <= 2 * h
        if not cand.any():
            cand = d <= d.min() + 2 * h
        c = cand_pts[cand]
        u = np.asarray(direction, dtype=float)
        u /= np.linalg.norm(u)
        top = c[np.argmax(c @ u)]
        cluster = c[np.linalg.norm(c - top, axis=1) <= 2 * h]
        _, p, _ = closest_on_surface(points, faces, cluster.mean(axis=0)[None])
        out.append(
            (
                name,
                p[0],
                f"{anatomy}. Rule: {rule_text(bones, direction)} "
                f"(scripts/build_landmarks.py); d_S = {d[cand].min():.2f} mm",
            )
        )
    return out


def main(argv=None) -> int:
    root = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("atlas", nargs="?", default=str(root / "resources" / "skull_atlas.vtp"))
    ap.add_argument("-o", "--output", default=str(root / "resources" / "skull_atlas.mrk.json"))
    args = ap.parse_args(argv)
    from atlasseg.core.io import read_mesh
    from atlasseg.core.io.markups import LandmarkSet, write_landmarks

    atlas = read_mesh(args.atlas, require_labels=True)
    rows = derive(atlas.points, atlas.faces, atlas.labels, atlas.table)
    lms = LandmarkSet(
        np.array([p for _, p, _ in rows]),
        tuple(n for n, _, _ in rows),
        tuple(str(i + 1) for i in range(len(rows))),
        tuple(d for _, _, d in rows),
        "LPS",
    )
    write_landmarks(lms, args.output)
    for name, p, _ in rows:
        print(f"{name:<22} {p[0]:8.2f} {p[1]:8.2f} {p[2]:8.2f}")
    print(f"wrote {args.output}: {len(rows)} landmarks", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
