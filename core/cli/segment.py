"""``atlasseg segment``: one patient, one atlas or several (fused by a vote)."""

from __future__ import annotations

import sys

from atlasseg.core.cli.common import (
    EXIT_VERDICT_FAILED,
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
    p.add_argument(
        "atlas",
        metavar="ATLAS",
        nargs="+",
        help="labelled atlas mesh (label array required); several atlases, a folder of them or "
        "a list file (one path per line) are fused by a locally weighted vote",
    )
    p.add_argument(
        "patient",
        metavar="PATIENT",
        help="patient surface mesh, or a scan: a DICOM folder or "
        "a volume file (its bone surface, in the scan's LPS mm)",
    )
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="labelled patient (.vtp/.vtk/.ply)")
    p.add_argument("--config", metavar="P.json", help="parameters as JSON (unknown keys are errors)")
    p.add_argument("--preset", choices=PRESET_NAMES, help="start from a preset")
    p.add_argument("--report", metavar="R.json", help="write a JSON report")
    p.add_argument("--stages-dir", metavar="DIR", help="write the aligned/warped atlas and per-stage labels")
    p.add_argument("--no-elastic", action="store_true", help="skip the thin-plate spline")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--save-config", metavar="P.json", help="write the effective parameters as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    _add_output_options(p)
    add_scan_options(p)
    p.add_argument(
        "--landmarks",
        metavar="FILE",
        help="atlas landmarks (.mrk.json/.fcsv/.csv; one atlas only); default: <atlas stem>.mrk.json beside each atlas",
    )
    p.add_argument(
        "--landmarks-out",
        metavar="PATH",
        help="transferred landmarks (default <OUT stem>.mrk.json, "
        "written whenever the atlas, or every atlas, has landmarks)",
    )
    p.add_argument(
        "--workers",
        type=int,
        help="processes for several atlases (default: one per atlas, at most the cores)",
    )
    p.add_argument(
        "--exclude-labels",
        metavar="LABELS",
        help="comma list of atlas label ids or names the patient never gets, e.g. "
        "'mandible,lower teeth' (absent labels are also found automatically)",
    )
    add_threads_option(p)
    p.set_defaults(func=with_threads(_cmd_segment))


def _add_output_options(p) -> None:
    """The optional outputs of ``segment``: per-label STL, label map, DICOM SEG."""
    p.add_argument(
        "--per-label-stl",
        metavar="DIR",
        help="also write one STL per label present on the result (<id>_<name>.stl; the folder is made if needed)",
    )
    p.add_argument(
        "--labelmap",
        metavar="MAP",
        help="scan as PATIENT: write its bone voxels' labels on the "
        "scan's grid (.seg.nrrd for Slicer, .nii.gz or .nrrd with a .ctbl)",
    )
    p.add_argument(
        "--dicom-seg",
        metavar="OUT.dcm",
        help="DICOM series as PATIENT: also write the label map "
        "as a DICOM Segmentation over the series (one segment per bone; needs highdicom: "
        "pip install 'atlasseg[dicom]')",
    )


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
    except Exception:  # noqa: BLE001 - reported by the checks below, in their order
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
    except Exception:  # noqa: BLE001 - a bad mesh: the pipeline's input checks report it, in their order
        return mesh, None


def _cmd_segment(args) -> int:
    atlas_paths, atlas_read, patient_read = _start_reading(args)
    from atlasseg.core.io import check_writable
    from atlasseg.core.landmarks import landmarks_output_path
    from atlasseg.core.runs.outputs import build_report, write_outputs

    params = params_from_args(args)
    check_labelled_output(args.output)
    if args.report:
        check_writable(args.report)
    check_scan_args(args)
    if args.dicom_seg:
        from atlasseg.core.volumes.dicom_seg import check_dicom_seg_output

        check_dicom_seg_output(args.patient, args.dicom_seg)
    atlas_paths = atlas_paths or expand_atlases(args.atlas)
    if args.per_label_stl:
        check_parts_folder(args.per_label_stl)
    if args.stages_dir:
        check_folder(args.stages_dir, "--stages-dir")
    atlases, notes = _read_atlases(args, atlas_paths, atlas_read)
    anchors = atlases[0][2]
    landmarks_out = args.landmarks_out or (landmarks_output_path(args.output) if anchors else None)
    if landmarks_out:
        check_landmarks_out(landmarks_out, anchors)
    check_paths(args, atlas_paths, [a[1] for a in atlases], landmarks_out)
    printer = ProgressPrinter(enabled=not args.quiet)
    if patient_read:
        (patient, geometry), scan = patient_read.result(), None
    else:
        (patient, scan), geometry = read_patient(args, on_event=printer), None
        if args.dicom_seg and scan is not None:  # refused before the run, nothing written
            from atlasseg.core.volumes.dicom_seg import check_dicom_seg_source

            check_dicom_seg_source(scan[0])
    result = _run(args, atlases, patient, params, printer, geometry, atlas_paths)
    report = build_report(
        result,
        atlas_path=atlas_paths[0] if len(atlas_paths) == 1 else atlas_paths,
        patient_path=args.patient,
        output=args.output,
    )
    _report_extras(report, result, atlases, notes, landmarks_out, scan, args.labelmap, args.dicom_seg)
    write_outputs(
        result,
        args.output,
        report,
        args.report,
        before_report=lambda: _extra_files(args, atlases[0][1], patient, result, scan, landmarks_out),
    )
    if args.save_config:
        params.to_json(args.save_config)
    for note in report["warnings"]:
        print(f"atlasseg: warning: {note}", file=sys.stderr)
    _print_summary(result, args.output, landmarks_out, len(atlases))
    if result.rigid.failed:
        print(
            f"atlasseg: the rigid fit failed (see the warning above and the report's rigid "
            f"message): the labels are likely wrong; all outputs were written; exit status "
            f"{EXIT_VERDICT_FAILED}",
            file=sys.stderr,
        )
        return EXIT_VERDICT_FAILED
    return 0


def _read_atlases(args, atlas_paths, atlas_read):
    """([(name, atlas mesh, anchors or None)], notes): the atlases with their landmarks
    (``--landmarks`` or each atlas's sidecar); several atlases carry landmarks only if
    every one has them. The options only one atlas takes are refused first."""
    from atlasseg.core.errors import AtlassegError
    from atlasseg.core.io import read_mesh
    from atlasseg.core.landmarks import atlas_anchors

    if len(atlas_paths) == 1:
        args.atlas = str(atlas_paths[0])
        atlas = atlas_read.result()
        return [(atlas_names(atlas_paths)[0], atlas, atlas_anchors(atlas, args.atlas, args.landmarks))], []
    if args.landmarks:
        raise AtlassegError(
            "--landmarks overrides the landmarks of a single atlas; with several atlases put "
            "<atlas stem>.mrk.json beside each"
        )
    if args.stages_dir:
        raise AtlassegError("--stages-dir works with one atlas only")
    if args.workers is not None and args.workers < 1:
        raise AtlassegError("--workers must be at least 1")
    atlases, notes = [], []
    for name, path in zip(atlas_names(atlas_paths), atlas_paths):
        mesh = read_mesh(path, require_labels=True)
        atlases.append((name, mesh, atlas_anchors(mesh, path, name=f"atlas {path}")))
    have = [a[2] is not None for a in atlases]
    if any(have) and not all(have):
        notes.append(f"only {sum(have)} of {len(have)} atlases have landmarks; no landmarks are transferred")
        atlases = [(n, m, None) for n, m, _ in atlases]
    return atlases, notes


def _run(args, atlases, patient, params, printer, geometry, atlas_paths):
    """The SegmentResult: the pipeline with one atlas, the fusion with several (each atlas
    with the structure groups beside it)."""
    from atlasseg.core.labels.groups import atlas_groups

    if len(atlases) == 1:
        from atlasseg.core.runs.pipeline import segment

        return segment(
            atlases[0][1],
            patient,
            params,
            on_event=printer,
            patient_geometry=geometry,
            landmarks=atlases[0][2],
            groups=atlas_groups(atlases[0][1], args.atlas),
        )
    from atlasseg.core.runs.fusion import FusionParams, segment_multi

    groups = {name: atlas_groups(mesh, path) for (name, mesh, _), path in zip(atlases, atlas_paths)}
    return segment_multi(
        atlases,
        patient,
        params,
        FusionParams(workers=args.workers),
        on_event=printer,
        groups=groups,
    )


def _report_extras(report, result, atlases, notes, landmarks_out, scan, labelmap, dicom_seg=None) -> None:
    """The landmark file (and, for one atlas, its anchoring), the notes and the atlases'
    landmark warnings, and the scan, added to ``report``."""
    from atlasseg.core.runs.outputs import scan_report

    lm = result.landmarks
    if lm is not None and result.fused:
        report["landmarks"]["file"] = str(landmarks_out)
    elif lm is not None:
        report["landmarks"] = {
            "file": str(landmarks_out),
            **atlases[0][2].to_dict(),
            **lm.to_dict(),
        }
    report["warnings"] = report["warnings"] + notes + [w for a in atlases if a[2] for w in a[2].warnings]
    if scan is not None:
        report["scan"] = scan_report(*scan, labelmap_path=labelmap)
        if dicom_seg:
            report["scan"]["dicom_seg"] = str(dicom_seg)


def _extra_files(args, atlas, patient, result, scan, landmarks_out) -> None:
    """The files written between the labelled mesh and the report: stage files (one
    atlas), the scan's label map, the per-label STLs, the landmarks."""
    from atlasseg.core.io.markups import write_landmarks
    from atlasseg.core.runs.outputs import write_label_parts, write_scan_labelmap

    if args.stages_dir:
        from atlasseg.core.runs.render import write_stage_files

        write_stage_files(args.stages_dir, atlas, patient, result.stages, result.mesh)
    if scan is not None and (args.labelmap or args.dicom_seg):
        write_scan_labelmap(scan, result.mesh, args.labelmap, dicom_seg=args.dicom_seg)
    if args.per_label_stl:
        write_label_parts(result.mesh, args.per_label_stl)
    if result.landmarks is not None:
        write_landmarks(result.landmarks.landmarks, landmarks_out)


def _print_summary(result, output, landmarks_out, n_atlases: int) -> None:
    lm = result.landmarks
    if lm is not None and result.fused:
        print(f"wrote {landmarks_out}: {len(lm.landmarks)} landmarks fused, mean spread {float(lm.spread.mean()):.4g}")
    elif lm is not None:
        print(
            f"wrote {landmarks_out}: {len(lm.landmarks)} landmarks, mean projection distance "
            f"{lm.projection_distance.mean():.4g}"
        )
    head = f"wrote {output}: {result.mesh.n_points} vertices, {len(set(result.mesh.label_counts()) - {0})} labels; "
    if result.fused:
        f = result.fusion
        dropped = f" (dropped: {', '.join(f.dropped)})" if f.dropped else ""
        print(
            f"{head}{len(f.used)} of {n_atlases} atlases voted{dropped}, mean agreement "
            f"{float(result.mesh.point_data['confidence'].mean()):.3f}; total {result.timings['total']:.2f} s"
        )
    else:
        print(
            f"{head}ICP rms {result.rigid.rms:.4g} scale {result.rigid.scale:.4f}; "
            f"total {result.timings.get('total', 0):.2f} s"
        )


def check_paths(args, atlas_paths, atlases, landmarks_out) -> None:
    """Refuse, before any work, an output that lands on an input of the run (every atlas and
    its sidecars, the patient and its sidecars or DICOM files, ``--landmarks``, ``--config``)
    or on another output (:func:`atlasseg.core.runs.output_guard.check_outputs`)."""
    from pathlib import Path

    from atlasseg.core.runs.output_guard import check_outputs, inputs_of
    from atlasseg.core.runs.outputs import part_file_names
    from atlasseg.core.runs.render import STAGE_FILES
    from atlasseg.core.volumes.labelmap_files import labelmap_sidecar

    inputs = inputs_of(*atlas_paths, args.patient, args.landmarks, args.config)
    out = Path(args.output)
    outputs = [
        ("mesh", out),
        ("colour table", out.with_suffix(".ctbl")),
        ("report", args.report),
        ("landmarks", landmarks_out),
        ("--save-config", args.save_config),
    ]
    if args.labelmap:
        outputs += [
            ("label map", args.labelmap),
            ("label map colour table", labelmap_sidecar(args.labelmap)),
        ]
    if args.dicom_seg:
        outputs += [("DICOM SEG", Path(args.dicom_seg))]
    if args.stages_dir:
        outputs += [("stage", Path(args.stages_dir) / name) for name, _ in STAGE_FILES]
    if args.per_label_stl:
        outputs += [("per-label STL", Path(args.per_label_stl) / name) for name in part_file_names(atlases)]
    check_outputs(inputs, [(what, p) for what, p in outputs if p is not None])


def check_folder(path, option: str) -> None:
    """Refuse, before any work, an output folder (made with its parents if needed) that
    cannot be made or written: the mesh is not written first only to fail there."""
    from pathlib import Path

    from atlasseg.core.errors import AtlassegError
    from atlasseg.core.io import check_writable

    folder = Path(path)
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise AtlassegError(f"{option} {path}: {folder} is not a folder")
    check_writable(folder / "patient_final.vtp")


def check_landmarks_out(path, anchors) -> None:
    """Refuse, before any work, a landmark output that is not a landmark file or not writable."""
    from atlasseg.core.errors import AtlassegError
    from atlasseg.core.io import check_writable
    from atlasseg.core.io.markups import landmark_format

    if anchors is None:
        raise AtlassegError(
            "--landmarks-out: the atlas has no landmarks (give --landmarks FILE or put <atlas stem>.mrk.json beside it)"
        )
    landmark_format(path)
    check_writable(path)


def check_parts_folder(path) -> None:
    """Refuse, before any work, a ``--per-label-stl`` folder that cannot be made or written."""
    from pathlib import Path

    from atlasseg.core.errors import AtlassegError
    from atlasseg.core.io import check_writable

    folder = Path(path)
    if folder.is_dir():
        check_writable(folder / "part.stl")
    elif folder.exists():
        raise AtlassegError(f"--per-label-stl {folder}: not a folder")
    else:
        check_writable(folder)  # its parent, where it will be made
