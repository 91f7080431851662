"""Writing a run's outputs in one order: labelled mesh, stage files, then the report.

A report on disk therefore means everything before it is complete (batch resume relies on
this). Every file is written atomically.
"""

from __future__ import annotations

import json
from typing import Any, Callable


def build_report(result, *, atlas_path, patient_path, output) -> dict[str, Any]:
    """The ``segment`` report of ``result`` plus the file names (the CLI's contract)."""
    report = result.report()
    report["atlas"] = str(atlas_path)
    report["patient_file"] = str(patient_path)
    report["output"] = str(output)
    return report


def write_outputs(result, output, report: dict | None = None, report_path=None,
                  before_report: Callable[[], Any] | None = None) -> None:
    """Write the labelled mesh (with its ``.ctbl``), then ``before_report()``, then the
    report, each atomically: a report on disk means everything before it is complete."""
    from atlasseg.core.io import write_mesh, write_text_atomic

    write_mesh(result.mesh, output, color_table=True)
    if before_report is not None:
        before_report()
    if report_path is not None and report is not None:
        write_text_atomic(report_path, json.dumps(report, indent=2) + "\n")


def scan_report(volume, surface, labelmap_path=None) -> dict[str, Any]:
    """The ``scan`` entry of a report when the patient was a scan: its grid, the threshold,
    the bone voxels and the label map written (if any)."""
    import numpy as np

    out = {
        "size": list(volume.size),
        "spacing": [float(v) for v in volume.spacing],
        "origin": [float(v) for v in volume.origin],
        "direction": [float(v) for v in volume.direction.ravel()],
        "units": volume.units,
        "threshold": float(surface.threshold),
        "threshold_method": surface.method,
        "bone_voxels": int(np.count_nonzero(surface.mask)),
        "components_kept": list(surface.components),
        "frame": "LPS mm",
    }
    if volume.series_uid:
        out["series_uid"] = volume.series_uid
    if labelmap_path is not None:
        out["labelmap"] = str(labelmap_path)
    return out


def write_scan_labelmap(scan, mesh, path) -> None:
    """Label the bone voxels of ``scan`` = (Volume, BoneSurface) by the segmented surface
    ``mesh`` and write the label map to ``path`` (atomically)."""
    from atlasseg.core.volumes.labelmap import labelmap_from_surface
    from atlasseg.core.volumes.reading import write_labelmap

    volume, surface = scan
    write_labelmap(labelmap_from_surface(volume, surface.mask, mesh), mesh.table, path)
