"""Scans on the command line: ``atlasseg info VOLUME|DICOMDIR``, the scan options of
``segment`` and ``batch``, and ``atlasseg atlas-from-labelmap``."""

from __future__ import annotations

import json

from atlasseg.core.cli.common import ProgressPrinter


# ---------------------------------------------------------------------------------------
# shared scan options
# ---------------------------------------------------------------------------------------
def add_scan_options(p) -> None:
    """--threshold, --series, --downsample, --smooth, --surface-points (a scan as patient)."""
    g = p.add_argument_group("scans (PATIENT is a DICOM folder or a .nii/.nii.gz/.nrrd/.nhdr/.mha/.mhd file)")
    g.add_argument(
        "--threshold",
        type=float,
        metavar="T",
        help="bone threshold in the scan's units (default: 300 for CT in HU, Otsu otherwise)",
    )
    g.add_argument("--series", metavar="UID", help="DICOM series to read when a folder holds several")
    g.add_argument(
        "--allow-gaps",
        action="store_true",
        help="DICOM: interpolate across more than two missing slices in a row (refused otherwise)",
    )
    g.add_argument(
        "--downsample",
        type=int,
        default=1,
        metavar="F",
        help="average F x F x F voxel blocks after reading (large scans)",
    )
    g.add_argument(
        "--smooth",
        type=int,
        default=0,
        metavar="N",
        help="windowed-sinc smoothing iterations of the bone surface (default 0)",
    )
    g.add_argument(
        "--surface-points",
        type=int,
        metavar="N",
        help="decimate the bone surface to about N vertices (default 150000; 0 = never)",
    )


#: the bounds of the scan options, checked before any work: (low, high), inclusive
SCAN_OPTION_RANGES = {
    "--downsample": (1, 32),
    "--smooth": (0, 1000),
    "--surface-points": (0, 20_000_000),
}
#: the fewest vertices a decimated bone surface may be asked for (0 = never decimate)
MIN_SURFACE_POINTS = 1000


def check_scan_options(args) -> None:
    """Refuse, before any work, a scan option out of its range (:data:`SCAN_OPTION_RANGES`):
    one line naming the option."""
    from atlasseg.core.fields import check_number

    values = {
        "--downsample": getattr(args, "downsample", 1),
        "--smooth": getattr(args, "smooth", 0),
        "--surface-points": getattr(args, "surface_points", None),
    }
    for option, value in values.items():
        if value is not None:
            check_number(value, option, *SCAN_OPTION_RANGES[option], integer=True)
    points = values["--surface-points"]
    if points is not None and 0 < points < MIN_SURFACE_POINTS:
        from atlasseg.core.errors import ConfigError

        raise ConfigError(f"--surface-points must be 0 (never decimate) or >= {MIN_SURFACE_POINTS}, got {points}")


def surface_params_from_args(args):
    from atlasseg.core.volumes.surface import TARGET_POINTS, SurfaceParams

    points = getattr(args, "surface_points", None)
    return SurfaceParams(
        threshold=getattr(args, "threshold", None),
        smooth_iterations=int(getattr(args, "smooth", 0) or 0),
        target_points=TARGET_POINTS if points is None else int(points),
    )


# ---------------------------------------------------------------------------------------
# info
# ---------------------------------------------------------------------------------------
def volume_summary(volume) -> dict:
    from atlasseg.core.volumes.surface import suggest_threshold

    lo, hi = volume.value_range()
    thr, how = suggest_threshold(volume)
    return {
        "source": volume.source,
        "size": list(volume.size),
        "spacing": [float(v) for v in volume.spacing],
        "origin": [float(v) for v in volume.origin],
        "direction": [[float(v) for v in row] for row in volume.direction],
        "dtype": str(volume.array.dtype),
        "value_range": [lo, hi],
        "units": volume.units,
        "modality": volume.modality,
        "series_uid": volume.series_uid,
        "suggested_threshold": thr,
        "threshold_method": how,
        "frame": "LPS mm",
        "geometry": volume.geometry.as_dict() if volume.geometry is not None else None,
        "notes": list(volume.notes),
    }


def cmd_volume_info(args) -> int:
    """``atlasseg info`` of a scan or a DICOM folder (the series, then the chosen one)."""
    from pathlib import Path

    from atlasseg.core.volumes.reading import (
        choose_series,
        is_dicomdir,
        list_dicom_series,
        read_volume,
    )

    path = Path(args.file)
    series = getattr(args, "series", None)
    listing = []
    if path.is_dir() or is_dicomdir(path):
        found = list_dicom_series(path)
        listing = [_series_entry(s) for s in found]
        if len(found) > 1 and series is None:
            try:
                choose_series(found, path)
            except Exception as exc:  # noqa: BLE001 - several of the same size: list them and stop
                return _print_series(args, listing, str(exc).removeprefix(f"{path}: "))
    vol = read_volume(path, series=series, allow_gaps=bool(getattr(args, "allow_gaps", False)))
    info = volume_summary(vol)
    if listing:
        info["series"] = listing
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    if listing:
        _print_series(args, listing, None)
    unit = " HU" if vol.units == "HU" else ""
    print(f"{args.file}" + (f" (series {vol.series_uid})" if vol.series_uid else ""))
    print("  size        " + " x ".join(str(v) for v in info["size"]) + f" voxels ({info['dtype']})")
    print("  spacing     " + " x ".join(f"{v:.6g}" for v in info["spacing"]) + " mm")
    print("  origin      (" + ", ".join(f"{v:.6g}" for v in info["origin"]) + ") mm, LPS")
    print(
        "  direction   "
        + "  ".join("(" + ", ".join(f"{v:.6g}" for v in col) + ")" for col in vol.direction.T)
        + "  (i, j, k axes)"
    )
    print(f"  values      {info['value_range'][0]:g} to {info['value_range'][1]:g}")
    print(
        f"  units       {'HU (Hounsfield)' if vol.units == 'HU' else 'raw (not HU)'}"
        + (f", modality {vol.modality}" if vol.modality else "")
    )
    print(f"  threshold   {info['suggested_threshold']:g}{unit} suggested for bone ({info['threshold_method']})")
    if vol.geometry is not None:
        print(f"  slices      {vol.geometry.describe()}")
    return 0


def _series_entry(s) -> dict:
    entry = {
        "uid": s.uid,
        "size": list(s.size),
        "modality": s.modality,
        "description": s.description,
        "excluded": s.excluded,
        "problem": s.problem,
    }
    if s.geometry is not None:
        entry["geometry"] = s.geometry.as_dict()
        entry["geometry_text"] = s.geometry.describe()
    return entry


def _print_series(args, listing, note) -> int:
    if getattr(args, "json", False):
        print(json.dumps({"source": str(args.file), "series": listing, "note": note}, indent=2))
        return 0
    print(f"{args.file}: {len(listing)} DICOM series")
    for s in listing:
        print(f"  {s['uid']}  {' x '.join(map(str, s['size']))}  {s['modality'] or '-'}  {s['description']}")
        why = f"not the scan: {s['excluded']}" if s.get("excluded") else s.get("problem") or s.get("geometry_text")
        if why:
            print(f"      {why}")
    if note:
        print(f"  {note}")
    return 0


# ---------------------------------------------------------------------------------------
# atlas-from-labelmap
# ---------------------------------------------------------------------------------------
def add_parser(sub) -> None:
    """Register ``atlasseg atlas-from-labelmap``."""
    p = sub.add_parser(
        "atlas-from-labelmap",
        help="build a labelled atlas mesh from a segmented CT (Slicer .seg.nrrd or a label volume)",
        description="Surface the labelled voxels of MAP and label each vertex by the nearest "
        "labelled voxel. Names and colours come from the .seg.nrrd segments, --names, or a "
        ".ctbl beside MAP.",
    )
    p.add_argument("labelmap", metavar="MAP", help=".seg.nrrd, or a label volume (.nii.gz, .nrrd, ...)")
    p.add_argument("--names", metavar="CTBL", help="Slicer colour table naming the label ids")
    p.add_argument("-o", "--output", required=True, metavar="ATLAS", help="atlas mesh (.vtp/.vtk/.ply)")
    p.add_argument(
        "--target-points",
        type=int,
        default=60_000,
        metavar="N",
        help="decimate to about N vertices (default 60000)",
    )
    p.add_argument("--smooth", type=int, default=20, metavar="N", help="smoothing iterations (default 20)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_atlas_from_labelmap)


def _cmd_atlas_from_labelmap(args) -> int:
    from atlasseg.core.cli.common import check_labelled_output
    from atlasseg.core.fields import check_number
    from atlasseg.core.io import write_mesh
    from atlasseg.core.volumes.labelmap import atlas_from_labelmap
    from atlasseg.core.volumes.reading import read_labelmap

    check_number(args.smooth, "--smooth", *SCAN_OPTION_RANGES["--smooth"], integer=True)
    check_number(
        args.target_points,
        "--target-points",
        MIN_SURFACE_POINTS,
        SCAN_OPTION_RANGES["--surface-points"][1],
        integer=True,
    )
    check_labelled_output(args.output)
    vol, table = read_labelmap(args.labelmap, names=args.names)
    printer = ProgressPrinter(enabled=not args.quiet)
    mesh = atlas_from_labelmap(
        vol,
        table,
        on_event=printer,
        target_points=args.target_points,
        smooth_iterations=args.smooth,
    )
    printer.close()
    write_mesh(mesh, args.output, color_table=True)
    print(f"wrote {args.output}: {mesh.n_points} vertices, {len(mesh.table)} labels (LPS mm)")
    return 0


# ---------------------------------------------------------------------------------------
# a scan as patient (segment, batch)
# ---------------------------------------------------------------------------------------
def check_scan_args(args) -> None:
    """Refuse, before any work, --labelmap without a scan or to an unwritable/unknown path."""
    from atlasseg.core.errors import AtlassegError
    from atlasseg.core.volumes.reading import check_labelmap_output, is_volume_path

    check_scan_options(args)
    if not is_volume_path(args.patient):
        given = [
            opt
            for opt, value in (
                ("--threshold", getattr(args, "threshold", None)),
                ("--series", getattr(args, "series", None)),
                ("--allow-gaps", getattr(args, "allow_gaps", None) or None),
                ("--surface-points", getattr(args, "surface_points", None)),
            )
            if value is not None
        ]
        given += ["--downsample"] if (getattr(args, "downsample", 1) or 1) != 1 else []
        given += ["--smooth"] if getattr(args, "smooth", 0) else []
        if given:
            raise AtlassegError(
                f"{', '.join(given)}: for a scan as PATIENT (a DICOM folder or a volume "
                f"file), not the mesh {args.patient}"
            )
    labelmap = getattr(args, "labelmap", None)
    if labelmap is not None:
        if not is_volume_path(args.patient):
            raise AtlassegError(
                f"--labelmap needs a scan as PATIENT (a DICOM folder or a volume file), not {args.patient}"
            )
        check_labelmap_output(labelmap)


def read_patient(args, on_event=None):
    """(patient mesh, scan) where scan is None for a mesh, else (Volume, BoneSurface)."""
    from atlasseg.core.io import read_mesh
    from atlasseg.core.volumes.reading import is_volume_path
    from atlasseg.core.volumes.surface import read_scan_surface

    if not is_volume_path(args.patient):
        return read_mesh(args.patient), None
    volume, surface = read_scan_surface(
        args.patient,
        series=getattr(args, "series", None),
        downsample=getattr(args, "downsample", 1) or 1,
        allow_gaps=bool(getattr(args, "allow_gaps", False)),
        params=surface_params_from_args(args),
        on_event=on_event,
    )
    return surface.mesh, (volume, surface)
