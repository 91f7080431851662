"""``atlasseg segment``: one patient, one atlas."""

from __future__ import annotations

import sys

import numpy as np

from atlasseg.core.cli.common import ProgressPrinter, check_labelled_output, params_from_args
from atlasseg.core.cli.volume import add_scan_options, check_scan_args, read_patient


def add_parser(sub) -> None:
    from atlasseg.core.params import PRESETS

    p = sub.add_parser(
        "segment",
        help="segment a patient mesh with a labelled atlas (ICP, thin-plate spline, label transfer)",
        description="Register ATLAS onto PATIENT (rigid ICP with scale, then a thin-plate spline) and "
        "give every patient vertex the label of its nearest warped-atlas vertex.",
    )
    p.add_argument("atlas", metavar="ATLAS", help="labelled atlas mesh (label array required)")
    p.add_argument("patient", metavar="PATIENT", help="patient surface mesh, or a scan: a DICOM folder or "
                   "a volume file (its bone surface, in the scan's LPS mm)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="labelled patient (.vtp/.vtk/.ply)")
    p.add_argument("--config", metavar="P.json", help="parameters as JSON (unknown keys are errors)")
    p.add_argument("--preset", choices=tuple(PRESETS), help="start from a preset")
    p.add_argument("--report", metavar="R.json", help="write a JSON report")
    p.add_argument("--stages-dir", metavar="DIR", help="write the aligned/warped atlas and per-stage labels")
    p.add_argument("--no-elastic", action="store_true", help="skip the thin-plate spline")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--save-config", metavar="P.json", help="write the effective parameters as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.add_argument("--labelmap", metavar="MAP", help="scan as PATIENT: write its bone voxels' labels on the "
                   "scan's grid (.seg.nrrd for Slicer, .nii.gz or .nrrd with a .ctbl)")
    add_scan_options(p)
    p.set_defaults(func=_cmd_segment)


def _cmd_segment(args) -> int:
    from atlasseg.core.io import check_writable, read_mesh
    from atlasseg.core.outputs import build_report, scan_report, write_outputs, write_scan_labelmap
    from atlasseg.core.pipeline import segment
    from atlasseg.core.render import write_stage_files

    params = params_from_args(args)
    check_labelled_output(args.output)
    if args.report:
        check_writable(args.report)
    check_scan_args(args)
    atlas = read_mesh(args.atlas, require_labels=True)
    printer = ProgressPrinter(enabled=not args.quiet)
    patient, scan = read_patient(args, on_event=printer)
    result = segment(atlas, patient, params, on_event=printer)

    def stage_files():
        if args.stages_dir:
            write_stage_files(args.stages_dir, atlas, patient, result.stages, result.mesh)
        if scan is not None and args.labelmap:
            write_scan_labelmap(scan, result.mesh, args.labelmap)

    report = build_report(result, atlas_path=args.atlas, patient_path=args.patient, output=args.output)
    if scan is not None:
        report["scan"] = scan_report(*scan, labelmap_path=args.labelmap)
    write_outputs(result, args.output, report, args.report, before_report=stage_files)
    if args.save_config:
        params.to_json(args.save_config)
    for note in result.warnings:
        print(f"atlasseg: warning: {note}", file=sys.stderr)
    t = result.timings
    print(
        f"wrote {args.output}: {result.mesh.n_points} vertices, "
        f"{len(set(np.unique(result.mesh.labels)) - {0})} labels; ICP rms {result.rigid.rms:.4g} "
        f"scale {result.rigid.scale:.4f}; total {t.get('total', 0):.2f} s"
    )
    return 0
