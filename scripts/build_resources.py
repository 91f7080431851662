"""Derive resources/ from ../shared/data (run: make resources).

* resources/skull_atlas.vtp (+ .ctbl): the default atlas, a union surface of the
  BodyParts3D skull bones at about 60k vertices. One label per bone (22 bones; paired bones
  keep their side). The 28 teeth become two regions, "upper teeth" and "lower teeth",
  because a CT or surface scan of a patient shows them fused to the jaws and single teeth
  cannot be told apart reliably by registration. The hyoid is left out: it is not attached
  to the skull, is absent from dry-skull scans such as the sample patient, and would only
  disturb the rigid fit.
* resources/skull_atlas.groups.json: the atlas's structure groups
  (:mod:`atlasseg.core.labels.groups`): the teeth go with their jaw, so a cranium without
  its mandible has no lower teeth, and one without both maxillae no upper teeth.
  ``--groups-only`` rewrites just this file from the atlas already in ``--out``.
* resources/sample_patient.vtp: the YahooJAPAN skull (a different person), unlabelled,
  in its own arbitrary units and pose.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from atlasseg.core.io import read_mesh, write_color_table, write_mesh, write_text_atomic
from atlasseg.core.labels.groups import groups_document, read_groups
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


# Structure groups: (name, labels, the labels whose absence takes the whole group with them).
GROUPS = (
    ("lower jaw", ("mandible", "lower teeth"), ("mandible",)),
    (
        "upper jaw",
        ("right maxilla", "left maxilla", "upper teeth"),
        ("right maxilla", "left maxilla"),
    ),
)


def write_groups(atlas, out: Path) -> Path:
    """``skull_atlas.groups.json`` in ``out`` from :data:`GROUPS`, read back against the
    atlas's table (every name must be one of its labels)."""
    path = out / "skull_atlas.groups.json"
    text = groups_document(GROUPS, "Teeth go with their jaw: written by scripts/build_resources.py")
    write_text_atomic(path, text, check=lambda tmp: read_groups(tmp, atlas.table))
    return path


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
    ap.add_argument("--groups-only", action="store_true", help="only rewrite skull_atlas.groups.json")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.groups_only:
        print(f"{write_groups(read_mesh(args.out / 'skull_atlas.vtp'), args.out)}")
        return 0

    parts = atlas_parts(args.shared / "bodyparts3d-skull")
    # keep the bone order of BONE_COLORS so label ids are stable and readable
    order = {name: i for i, name in enumerate(BONE_COLORS)}
    parts.sort(key=lambda p: order[p.name])
    atlas = atlas_from_parts(parts, surface="union", target_points=args.target_points)
    write_mesh(atlas, args.out / "skull_atlas.vtp")
    write_color_table(atlas.table, args.out / "skull_atlas.ctbl")
    print(f"skull_atlas.vtp: {atlas}")
    print(f"{write_groups(atlas, args.out)}")

    patient = read_mesh(args.shared / "yahoo-skull" / "skull.obj")
    write_mesh(patient, args.out / "sample_patient.vtp")
    print(f"sample_patient.vtp: {patient}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
