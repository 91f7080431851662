"""``atlasseg segment``: one patient, one atlas."""

from __future__ import annotations

import sys

from atlasseg.core.cli.common import (
    ProgressPrinter,
    add_threads_option,
    check_labelled_output,
    params_from_args,
    with_threads,
)
from atlasseg.core.cli.landmarks import atlas_names, expand_atlases
from atlasseg.core.cli.volume import add_scan_options, check_scan_args, read_patient


def add_parser(sub) -> None:
    from atlasseg.core.presets import PRESET_NAMES

    p = sub.add_parser(
        "segment",
        help="segment a patient mesh with a labelled atlas (ICP, thin-plate spline, label transfer)",
        description="Register ATLAS onto PATIENT (rigid ICP with scale, then a thin-plate spline) and "
        "give every patient vertex the label of its nearest warped-atlas vertex.",
    )
    p.add_argument("atlas", metavar="ATLAS", nargs="+",
                   help="labelled atlas mesh (label array required); several atlases, a folder of them or "
                   "a list file (one path per line) are fused by a locally weighted vote")
    p.add_argument("patient", metavar="PATIENT", help="patient surface mesh, or a scan: a DICOM folder or "
                   "a volume file (its bone surface, in the scan's LPS mm)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="labelled patient (.vtp/.vtk/.ply)")
    p.add_argument("--config", metavar="P.json", help="parameters as JSON (unknown keys are errors)")
    p.add_argument("--preset", choices=PRESET_NAMES, help="start from a preset")
    p.add_argument("--report", metavar="R.json", help="write a JSON report")
    p.add_argument("--stages-dir", metavar="DIR", help="write the aligned/warped atlas and per-stage labels")
    p.add_argument("--no-elastic", action="store_true", help="skip the thin-plate spline")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--save-config", metavar="P.json", help="write the effective parameters as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.add_argument("--labelmap", metavar="MAP", help="scan as PATIENT: write its bone voxels' labels on the "
                   "scan's grid (.seg.nrrd for Slicer, .nii.gz or .nrrd with a .ctbl)")
    add_scan_options(p)
    p.add_argument("--landmarks", metavar="FILE", help="atlas landmarks (.mrk.json/.fcsv/.csv; one atlas only); "
                   "default: <atlas stem>.mrk.json beside each atlas")
    p.add_argument("--landmarks-out", metavar="PATH", help="transferred landmarks (default <OUT stem>.mrk.json, "
                   "written whenever the atlas, or every atlas, has landmarks)")
    p.add_argument("--workers", type=int, help="processes for several atlases (default: one per atlas, at "
                   "most the cores)")
    p.add_argument("--exclude-labels", metavar="LABELS",
                   help="comma list of atlas label ids or names the patient never gets, e.g. "
                   "'mandible,lower teeth' (absent labels are also found automatically)")
    add_threads_option(p)
    p.set_defaults(func=with_threads(_cmd_segment))


def _start_reading(args):
    """(atlas paths, atlas future, patient future): a single atlas and a mesh patient are
    read on threads while the registration's modules import (VTK's readers release the
    GIL). A future is None where the input is read later (several atlases, a scan); a
    read error is raised where the result is taken, in the order the checks had."""
    from concurrent.futures import ThreadPoolExecutor

    from atlasseg.core.io import read_mesh
    from atlasseg.core.volumes.reading import is_volume_path

    try:
        atlas_paths = expand_atlases(args.atlas)
    except Exception:  # reported by the checks below, in their order
        return None, None, None
    pool = ThreadPoolExecutor(2, thread_name_prefix="atlasseg-read")
    atlas = pool.submit(read_mesh, atlas_paths[0], require_labels=True) if len(atlas_paths) == 1 else None
    patient = pool.submit(_read_with_geometry, args.patient) if not is_volume_path(args.patient) and atlas else None
    pool.shutdown(wait=False)
    return atlas_paths, atlas, patient


def _read_with_geometry(path):
    """(mesh, SurfaceGeometry): the patient and its normals, areas and volume (numpy only,
    so this overlaps the imports of scipy and the registration too; 0.3 s at 650k vertices)."""
    from atlasseg.core.geometry import SurfaceGeometry
    from atlasseg.core.io import read_mesh

    mesh = read_mesh(path)
    try:
        return mesh, SurfaceGeometry.of(mesh.points, mesh.faces)
    except Exception:  # a bad mesh: the pipeline's input checks report it, in their order
        return mesh, None


def _cmd_segment(args) -> int:
    atlas_paths, atlas_read, patient_read = _start_reading(args)
    from atlasseg.core.io import check_writable
    from atlasseg.core.io.markups import write_landmarks
    from atlasseg.core.landmarks import atlas_anchors, landmarks_output_path
    from atlasseg.core.runs.outputs import (
        build_report,
        scan_report,
        write_outputs,
        write_scan_labelmap,
    )
    from atlasseg.core.runs.pipeline import segment
    from atlasseg.core.runs.render import write_stage_files

    params = params_from_args(args)
    check_labelled_output(args.output)
    if args.report:
        check_writable(args.report)
    check_scan_args(args)
    atlas_paths = atlas_paths or expand_atlases(args.atlas)
    if len(atlas_paths) > 1:
        return _segment_multi(args, params, atlas_paths)
    args.atlas = str(atlas_paths[0])
    atlas = atlas_read.result()
    anchors = atlas_anchors(atlas, args.atlas, args.landmarks)
    landmarks_out = args.landmarks_out or (landmarks_output_path(args.output) if anchors else None)
    if landmarks_out:
        check_landmarks_out(landmarks_out, anchors)
    printer = ProgressPrinter(enabled=not args.quiet)
    if patient_read:
        (patient, geometry), scan = patient_read.result(), None
    else:
        (patient, scan), geometry = read_patient(args, on_event=printer), None
    result = segment(atlas, patient, params, on_event=printer, patient_geometry=geometry, landmarks=anchors)
    lm = result.landmarks  # transferred alongside the labels

    def stage_files():
        if args.stages_dir:
            write_stage_files(args.stages_dir, atlas, patient, result.stages, result.mesh)
        if scan is not None and args.labelmap:
            write_scan_labelmap(scan, result.mesh, args.labelmap)
        if lm is not None:
            write_landmarks(lm.landmarks, landmarks_out)

    report = build_report(result, atlas_path=args.atlas, patient_path=args.patient, output=args.output)
    if lm is not None:
        report["landmarks"] = {"file": str(landmarks_out), **anchors.to_dict(), **lm.to_dict()}
        report["warnings"] = list(report.get("warnings", [])) + list(anchors.warnings)
    if scan is not None:
        report["scan"] = scan_report(*scan, labelmap_path=args.labelmap)
    write_outputs(result, args.output, report, args.report, before_report=stage_files)
    if args.save_config:
        params.to_json(args.save_config)
    for note in result.warnings + (anchors.warnings if anchors else ()):
        print(f"atlasseg: warning: {note}", file=sys.stderr)
    if lm is not None:
        print(f"wrote {landmarks_out}: {len(lm.landmarks)} landmarks, mean projection distance "
              f"{lm.projection_distance.mean():.4g}")
    t = result.timings
    print(
        f"wrote {args.output}: {result.mesh.n_points} vertices, "
        f"{len(set(result.mesh.label_counts()) - {0})} labels; ICP rms {result.rigid.rms:.4g} "
        f"scale {result.rigid.scale:.4f}; total {t.get('total', 0):.2f} s"
    )
    return 0


def check_landmarks_out(path, anchors) -> None:
    """Refuse, before any work, a landmark output that is not a landmark file or not writable."""
    from atlasseg.core.errors import AtlassegError
    from atlasseg.core.io import check_writable
    from atlasseg.core.io.markups import landmark_format

    if anchors is None:
        raise AtlassegError("--landmarks-out: the atlas has no landmarks (give --landmarks FILE or put "
                            "<atlas stem>.mrk.json beside it)")
    landmark_format(path)
    check_writable(path)


def _segment_multi(args, params, atlas_paths) -> int:
    """Several atlases: each registered on its own, labels voted, landmarks fused."""
    from atlasseg.core.errors import AtlassegError
    from atlasseg.core.io import read_mesh
    from atlasseg.core.io.markups import write_landmarks
    from atlasseg.core.landmarks import atlas_anchors, landmarks_output_path
    from atlasseg.core.runs import outputs
    from atlasseg.core.runs.fusion import FusionParams, segment_multi

    if args.landmarks:
        raise AtlassegError("--landmarks overrides the landmarks of a single atlas; with several atlases put "
                            "<atlas stem>.mrk.json beside each")
    if args.stages_dir:
        raise AtlassegError("--stages-dir works with one atlas only")
    if args.workers is not None and args.workers < 1:
        raise AtlassegError("--workers must be at least 1")
    names = atlas_names(atlas_paths)
    atlases, notes = [], []
    for name, path in zip(names, atlas_paths):
        mesh = read_mesh(path, require_labels=True)
        atlases.append((name, mesh, atlas_anchors(mesh, path, name=f"atlas {path}")))
    have = [a[2] is not None for a in atlases]
    if any(have) and not all(have):
        notes.append(f"only {sum(have)} of {len(have)} atlases have landmarks; no landmarks are transferred")
        atlases = [(n, m, None) for n, m, _ in atlases]
    landmarks_out = args.landmarks_out or (landmarks_output_path(args.output) if all(have) else None)
    if landmarks_out:
        check_landmarks_out(landmarks_out, atlases[0][2])
    printer = ProgressPrinter(enabled=not args.quiet)
    patient, scan = read_patient(args, on_event=printer)
    result = segment_multi(atlases, patient, params, FusionParams(workers=args.workers), on_event=printer)

    def extra_files():
        if scan is not None and args.labelmap:
            outputs.write_scan_labelmap(scan, result.mesh, args.labelmap)
        if result.landmarks is not None:
            write_landmarks(result.landmarks.landmarks, landmarks_out)

    report = result.report()
    report.update(atlas=[str(p) for p in atlas_paths], patient_file=str(args.patient), output=str(args.output))
    if result.landmarks is not None:
        report["landmarks"]["file"] = str(landmarks_out)
    report["warnings"] = report["warnings"] + notes + [w for a in atlases if a[2] for w in a[2].warnings]
    if scan is not None:
        report["scan"] = outputs.scan_report(*scan, labelmap_path=args.labelmap)
    outputs.write_outputs(result, args.output, report, args.report, before_report=extra_files)
    if args.save_config:
        params.to_json(args.save_config)
    for note in report["warnings"]:
        print(f"atlasseg: warning: {note}", file=sys.stderr)
    if result.landmarks is not None:
        print(f"wrote {landmarks_out}: {len(result.landmarks.landmarks)} landmarks fused, mean spread "
              f"{float(result.landmarks.spread.mean()):.4g}")
    dropped = f" (dropped: {', '.join(result.dropped)})" if result.dropped else ""
    print(f"wrote {args.output}: {result.mesh.n_points} vertices, "
          f"{len(set(result.mesh.label_counts()) - {0})} labels; {len(result.used)} of {len(atlases)} "
          f"atlases voted{dropped}, mean agreement {float(result.mesh.point_data['confidence'].mean()):.3f}; "
          f"total {result.timings['total']:.2f} s")
    return 0
