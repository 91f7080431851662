"""Derive resources/ from ../shared/data (run: make resources).

* resources/skull_atlas.vtp (+ .ctbl): the default atlas, a union surface of the
  BodyParts3D skull bones at about 60k vertices. One label per bone (22 bones; paired bones
  keep their side). The 28 teeth become two regions, "upper teeth" and "lower teeth",
  because a CT or surface scan of a patient shows them fused to the jaws and single teeth
  cannot be told apart reliably by registration. The hyoid is left out: it is not attached
  to the skull, is absent from dry-skull scans such as the sample patient, and would only
  disturb the rigid fit.
* resources/sample_patient.vtp: the YahooJAPAN skull (a different person), unlabelled,
  in its own arbitrary units and pose.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from atlasseg.core.io import read_mesh, write_color_table, write_mesh
from atlasseg.core.labels.parts import Part, atlas_from_parts

ROOT = Path(__file__).resolve().parents[1]  # the checkout: resources/ and ../shared/data

# Bone colours (RGB), loosely after anatomy atlases: one hue per bone, paired bones close.
BONE_COLORS = {
    "frontal bone": (70, 110, 200),
    "occipital bone": (200, 180, 60),
    "sphenoid bone": (190, 80, 160),
    "right temporal bone": (80, 190, 160),
    "left temporal bone": (60, 160, 130),
    "ethmoid": (230, 120, 60),
    "right parietal bone": (120, 170, 230),
    "left parietal bone": (150, 200, 240),
    "right zygomatic bone": (170, 60, 200),
    "left zygomatic bone": (130, 40, 170),
    "right lacrimal bone": (240, 230, 70),
    "left lacrimal bone": (210, 200, 40),
    "right nasal bone": (240, 60, 120),
    "left nasal bone": (200, 40, 90),
    "right maxilla": (60, 190, 200),
    "left maxilla": (230, 180, 110),
    "right palatine bone": (150, 80, 40),
    "left palatine bone": (180, 110, 60),
    "right inferior nasal concha": (100, 60, 180),
    "left inferior nasal concha": (60, 40, 140),
    "vomer": (40, 130, 220),
    "mandible": (90, 180, 80),
    "upper teeth": (250, 250, 235),
    "lower teeth": (225, 215, 180),
}


def atlas_parts(data: Path) -> list[Part]:
    parts = []
    with open(data / "parts.csv", newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            name = row["name"]
            if name == "hyoid bone":
                continue
            if row["group"] == "tooth":
                name = "upper teeth" if " upper " in f" {name} " else "lower teeth"
            parts.append(Part(read_mesh(data / row["file"]), name, BONE_COLORS[name]))
    return parts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--out", type=Path, default=ROOT / "resources")
    ap.add_argument("--target-points", type=int, default=60000)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    parts = atlas_parts(args.shared / "bodyparts3d-skull")
    # keep the bone order of BONE_COLORS so label ids are stable and readable
    order = {name: i for i, name in enumerate(BONE_COLORS)}
    parts.sort(key=lambda p: order[p.name])
    atlas = atlas_from_parts(parts, surface="union", target_points=args.target_points)
    write_mesh(atlas, args.out / "skull_atlas.vtp")
    write_color_table(atlas.table, args.out / "skull_atlas.ctbl")
    print(f"skull_atlas.vtp: {atlas}")

    patient = read_mesh(args.shared / "yahoo-skull" / "skull.obj")
    write_mesh(patient, args.out / "sample_patient.vtp")
    print(f"sample_patient.vtp: {patient}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
