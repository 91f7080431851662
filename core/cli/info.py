"""``atlasseg info``: describe a mesh, a scan or a DICOM folder (its series, with their
slice geometry: gantry tilt, slice distances, gaps)."""

from __future__ import annotations

import json

from atlasseg.core.cli.common import AtlassegError  # noqa: F401


def add_parser(sub) -> None:
    p = sub.add_parser(
        "info",
        help="describe a mesh (points, faces, labels) or a scan (grid, values, bone threshold)",
    )
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--series", metavar="UID", help="DICOM folder: describe this series")
    p.add_argument(
        "--allow-gaps",
        action="store_true",
        help="DICOM folder: interpolate across more than two missing slices in a row",
    )
    p.set_defaults(func=_cmd_info)


def mesh_summary(mesh) -> dict:
    """Points, faces, bounds, components and per-label counts/areas of ``mesh``."""
    from atlasseg.core.graph import components, label_areas

    lo, hi = mesh.bounds()
    n_comp, _ = components(mesh.faces, mesh.n_points)
    counts = mesh.label_counts()
    areas = label_areas(mesh.points, mesh.faces, mesh.labels)
    labels = []
    ids = sorted(set(counts) | {lab.id for lab in mesh.table})
    for lid in ids:
        lab = mesh.table.get(lid)
        labels.append(
            {
                "id": lid,
                "name": mesh.table.name_of(lid),
                "color": list(lab.color) if lab else None,
                "vertices": counts.get(lid, 0),
                "area": round(areas.get(lid, 0.0), 3),
            }
        )
    return {
        "points": mesh.n_points,
        "faces": mesh.n_faces,
        "bounds_min": [float(v) for v in lo],
        "bounds_max": [float(v) for v in hi],
        "size": [float(v) for v in hi - lo],
        "components": n_comp,
        "has_labels": mesh.has_labels,
        "labelled_fraction": mesh.labelled_fraction,
        "labels": labels,
        "point_arrays": sorted(mesh.point_data),
    }


def _cmd_info(args) -> int:
    from atlasseg.core.io import read_mesh
    from atlasseg.core.volumes.reading import is_volume_path

    if is_volume_path(args.file):  # a scan or a DICOM folder
        from atlasseg.core.cli.volume import cmd_volume_info

        return cmd_volume_info(args)

    mesh = read_mesh(args.file)
    info = mesh_summary(mesh)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{args.file}")
    print(f"  points      {info['points']}")
    print(f"  faces       {info['faces']}")
    print("  bounds      " + "  ".join(f"[{a:.3f}, {b:.3f}]" for a, b in zip(info["bounds_min"], info["bounds_max"])))
    print("  size        " + " x ".join(f"{s:.3f}" for s in info["size"]))
    print(f"  components  {info['components']}")
    if info["point_arrays"]:
        print(f"  arrays      {', '.join(info['point_arrays'])}")
    if not mesh.has_labels:
        print("  labels      none (no 'label' array)")
        return 0
    print(f"  labels      {len(mesh.table)} in table, {info['labelled_fraction']:.1%} of vertices labelled")
    print(f"  {'id':>4}  {'name':<36} {'colour':<13} {'vertices':>9} {'area':>12}")
    for lab in info["labels"]:
        col = "#{:02x}{:02x}{:02x}".format(*lab["color"]) if lab["color"] else "-"
        print(f"  {lab['id']:>4}  {lab['name']:<36} {col:<13} {lab['vertices']:>9} {lab['area']:>12.1f}")
    return 0
