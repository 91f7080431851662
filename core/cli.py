"""The ``atlasseg`` command line: argparse on the same core functions the GUI uses.

Every user-caused failure is an :class:`~core.errors.AtlassegError`; it is printed as one
line on stderr (``atlasseg: error: ...``) and the exit status is 2. No tracebacks.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from core.errors import AtlassegError

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130


# ---------------------------------------------------------------------------------------
# progress on stderr
# ---------------------------------------------------------------------------------------
class ProgressPrinter:
    """Draws a one-line progress bar on a terminal, or one line per stage otherwise."""

    def __init__(self, stream=None, enabled: bool = True) -> None:
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._stage = None
        self._t0 = time.perf_counter()

    def __call__(self, event) -> None:
        from core.progress import Progress

        if not self.enabled or not isinstance(event, Progress):
            return
        if self.tty:
            width = 28
            done = int(round(width * min(max(event.fraction, 0.0), 1.0)))
            bar = "#" * done + "-" * (width - done)
            msg = event.message[:50]
            self.stream.write(f"\r{event.stage:>9} [{bar}] {event.fraction:4.0%} {msg:<50}")
            if event.fraction >= 1.0:
                self.stream.write("\n")
            self.stream.flush()
        elif event.stage != self._stage:
            self.stream.write(f"[{time.perf_counter() - self._t0:6.1f}s] {event.stage}: {event.message}\n")
            self.stream.flush()
        self._stage = event.stage

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


LABEL_FORMATS = (".vtp", ".vtk", ".ply")


def check_labelled_output(path: str) -> None:
    """Refuse, before any work, an output path whose format cannot hold labels."""
    from core.io import check_writable

    suffix = Path(path).suffix.lower()
    if suffix not in LABEL_FORMATS:
        raise AtlassegError(
            f"cannot write {path}: {suffix or '(no extension)'} cannot store labels (unknown output "
            f"format for a labelled mesh); use {', '.join(LABEL_FORMATS)}"
        )
    check_writable(path)


def _expand(patterns: list[str]) -> list[str]:
    out = []
    for pat in patterns:
        hits = sorted(glob.glob(pat)) if any(c in pat for c in "*?[") else [pat]
        if not hits:
            raise AtlassegError(f"no files match {pat!r}")
        out.extend(hits)
    return out


# ---------------------------------------------------------------------------------------
# info
# ---------------------------------------------------------------------------------------
def _add_info(sub) -> None:
    p = sub.add_parser("info", help="describe a mesh: points, faces, bounds, components, labels")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_cmd_info)


def mesh_summary(mesh) -> dict:
    """Points, faces, bounds, components and per-label counts/areas of ``mesh``."""
    from core.graph import components, label_areas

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
    from core.io import read_mesh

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
        col = "#%02x%02x%02x" % tuple(lab["color"]) if lab["color"] else "-"
        print(f"  {lab['id']:>4}  {lab['name']:<36} {col:<13} {lab['vertices']:>9} {lab['area']:>12.1f}")
    return 0


# ---------------------------------------------------------------------------------------
# atlas-from-parts
# ---------------------------------------------------------------------------------------
def _add_atlas_from_parts(sub) -> None:
    p = sub.add_parser(
        "atlas-from-parts",
        help="build a labelled atlas from one mesh per structure",
        description="Build a labelled atlas from one closed surface per structure "
        "(BodyParts3D, Slicer segment exports). Parts with the same name share a label.",
    )
    p.add_argument("parts", nargs="+", metavar="PART", help="part meshes (globs allowed)")
    p.add_argument("-o", "--output", required=True, metavar="ATLAS", help="output atlas (.vtp/.vtk/.ply)")
    p.add_argument("--names", metavar="CSV", help="CSV of file,name[,colour] (a header row is optional)")
    p.add_argument("--surface", choices=("concat", "union"), default="concat",
                   help="concat: parts side by side; union: one isosurface-like surface (default: concat)")
    p.add_argument("--target-points", type=int, metavar="N", help="approximate vertex count of the atlas")
    p.add_argument("--voxel-size", type=float, metavar="MM", help="grid spacing for --surface union")
    p.set_defaults(func=_cmd_atlas_from_parts)


def _cmd_atlas_from_parts(args) -> int:
    from core.io import write_mesh
    from core.parts import iter_atlas_from_parts, load_parts, read_names_csv
    from core.progress import run_to_end

    check_labelled_output(args.output)
    if args.target_points is not None and args.target_points < 100:
        raise AtlassegError("--target-points must be at least 100")
    names = read_names_csv(args.names) if args.names else None
    parts = load_parts(_expand(args.parts), names)
    printer = ProgressPrinter()
    atlas = run_to_end(
        iter_atlas_from_parts(parts, surface=args.surface, target_points=args.target_points,
                              voxel_size=args.voxel_size),
        printer,
    )
    write_mesh(atlas, args.output, color_table=True)
    print(f"wrote {args.output}: {atlas.n_points} points, {atlas.n_faces} faces, {len(atlas.table)} labels")
    return 0


# ---------------------------------------------------------------------------------------
# segment
# ---------------------------------------------------------------------------------------
def _add_segment(sub) -> None:
    p = sub.add_parser(
        "segment",
        help="segment a patient mesh with a labelled atlas (ICP, thin-plate spline, label transfer)",
        description="Register ATLAS onto PATIENT (rigid ICP with scale, then a thin-plate spline) and "
        "give every patient vertex the label of its nearest warped-atlas vertex.",
    )
    p.add_argument("atlas", metavar="ATLAS", help="labelled atlas mesh (label array required)")
    p.add_argument("patient", metavar="PATIENT", help="patient surface mesh")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="labelled patient (.vtp/.vtk/.ply)")
    p.add_argument("--config", metavar="P.json", help="parameters as JSON (unknown keys are errors)")
    p.add_argument("--preset", choices=("default", "paper", "fast"), help="start from a preset")
    p.add_argument("--report", metavar="R.json", help="write a JSON report")
    p.add_argument("--stages-dir", metavar="DIR", help="write the aligned/warped atlas and per-stage labels")
    p.add_argument("--no-elastic", action="store_true", help="skip the thin-plate spline")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--save-config", metavar="P.json", help="write the effective parameters as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_segment)


def params_from_args(args):
    """SegmentParams from --preset, --config, --no-elastic and --seed."""
    from dataclasses import replace

    from core.params import SegmentParams, preset_params

    base = preset_params(args.preset) if getattr(args, "preset", None) else None
    if getattr(args, "config", None):
        params = SegmentParams.from_json(args.config, base=base)
    else:
        params = base or SegmentParams()
    if getattr(args, "no_elastic", False):
        params = replace(params, elastic_enabled=False)
    if getattr(args, "seed", None) is not None:
        params = replace(params, seed=int(args.seed))
    return params


def _cmd_segment(args) -> int:
    from core.io import check_writable, read_mesh
    from core.outputs import build_report, write_outputs
    from core.pipeline import segment
    from core.render import write_stage_files

    params = params_from_args(args)
    check_labelled_output(args.output)
    if args.report:
        check_writable(args.report)
    atlas = read_mesh(args.atlas, require_labels=True)
    patient = read_mesh(args.patient)
    printer = ProgressPrinter(enabled=not args.quiet)
    result = segment(atlas, patient, params, on_event=printer)

    def stage_files():
        if args.stages_dir:
            write_stage_files(args.stages_dir, atlas, patient, result.stages, result.mesh)

    report = build_report(result, atlas_path=args.atlas, patient_path=args.patient, output=args.output)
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


# ---------------------------------------------------------------------------------------
# evaluate
# ---------------------------------------------------------------------------------------
def _add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="accuracy, per-label Dice and boundary error against a truth")
    p.add_argument("predicted", metavar="PRED")
    p.add_argument("truth", metavar="TRUTH")
    p.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    p.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args) -> int:
    from core.evaluate import evaluate_meshes, format_evaluation
    from core.io import read_mesh, write_text_atomic

    pred = read_mesh(args.predicted, require_labels=True)
    truth = read_mesh(args.truth, require_labels=True)
    if pred.n_points != truth.n_points:
        print(f"atlasseg: warning: {pred.n_points} vs {truth.n_points} vertices; comparing with the "
              "nearest truth vertex", file=sys.stderr)
    ev = evaluate_meshes(pred, truth)
    print(format_evaluation(ev))
    if args.json:
        write_text_atomic(args.json, json.dumps(ev.to_dict(), indent=2) + "\n")
    return 0


# ---------------------------------------------------------------------------------------
# render
# ---------------------------------------------------------------------------------------
def _add_render(sub) -> None:
    p = sub.add_parser("render", help="render a labelled mesh, or a stages dir as a montage, to PNG")
    p.add_argument("source", metavar="MESH|STAGES_DIR")
    p.add_argument("-o", "--output", required=True, metavar="PNG")
    p.set_defaults(func=_cmd_render)


def _cmd_render(args) -> int:
    from core.io import check_writable
    from core.render import render_any

    check_writable(args.output)
    if not Path(args.output).suffix.lower() == ".png":
        raise AtlassegError(f"cannot write {args.output}: the output must be a .png file")
    render_any(args.source, args.output)
    print(f"wrote {args.output}")
    return 0


# ---------------------------------------------------------------------------------------
# validate
# ---------------------------------------------------------------------------------------
def _add_validate(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="accuracy on synthetic patients made from the atlas, with known truth",
        description="Make synthetic patients from ATLAS (new tessellation, smooth deformation, "
        "noise, missing parts, random pose and scale) and report the accuracy of each parameter "
        "set beside the ideal-registration ceiling, rigid-only and no-cleanup.",
    )
    p.add_argument("atlas", metavar="ATLAS")
    p.add_argument("--cases", type=int, default=6, help="number of synthetic patients (default 6)")
    p.add_argument("--deform", type=float, default=0.08,
                   help="deformation amplitude, fraction of the RMS radius (default 0.08)")
    p.add_argument("--noise", type=float, default=0.002, help="noise sigma, fraction of the diagonal")
    p.add_argument("--scale-range", type=float, nargs=2, default=(0.7, 1.4), metavar=("LO", "HI"))
    p.add_argument("--missing", default="none,mandible,top",
                   help="comma list of missing-part modes to cycle through: none, mandible, top")
    p.add_argument("--patient-points", type=int, help="vertices per synthetic patient (default 1.3x atlas)")
    p.add_argument("--params", metavar="grid.json", help="parameter sets: {name: config} or [config, ...]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="OUT", help="write every case score as JSON")
    p.add_argument("--save-cases", metavar="DIR", help="write each synthetic patient and its truth")
    p.set_defaults(func=_cmd_validate)


def _cmd_validate(args) -> int:
    from core.io import read_mesh, write_mesh, write_text_atomic
    from core.validate import (MISSING_MODES, CaseScore, default_specs, iter_validate, load_param_grid,
                               make_case, scores_to_json, summarise)

    if args.cases < 1:
        raise AtlassegError("--cases must be at least 1")
    missing = [m.strip() for m in args.missing.split(",") if m.strip()]
    bad = [m for m in missing if m not in MISSING_MODES]
    if bad or not missing:
        raise AtlassegError(f"--missing: unknown mode(s) {bad}; use {', '.join(MISSING_MODES)}")
    lo, hi = args.scale_range
    if not 0 < lo <= hi:
        raise AtlassegError("--scale-range needs 0 < LO <= HI")
    grid = load_param_grid(args.params)
    atlas = read_mesh(args.atlas, require_labels=True)
    specs = default_specs(args.cases, deform=args.deform, noise=args.noise, scale_range=(lo, hi),
                          missing=missing, patient_points=args.patient_points, seed=args.seed)
    if args.save_cases:
        Path(args.save_cases).mkdir(parents=True, exist_ok=True)
        for spec in specs:
            case = make_case(atlas, spec)
            write_mesh(case.patient, Path(args.save_cases) / f"case{spec.seed}.vtp")
            write_mesh(case.patient.with_labels(case.truth, atlas.table),
                       Path(args.save_cases) / f"case{spec.seed}_truth.vtp")
    scores = []
    printer = ProgressPrinter()
    for item in iter_validate(atlas, specs, grid):
        if isinstance(item, CaseScore):
            scores.append(item)
            print(f"  {item.params_name}: {item.case}: accuracy {item.accuracy:.4f} "
                  f"(ideal {item.ideal_accuracy:.4f}, rigid {item.rigid_accuracy:.4f}) {item.seconds:.1f} s",
                  file=sys.stderr)
        else:
            printer(item)
    print(summarise(scores))
    if args.json:
        write_text_atomic(args.json, json.dumps(scores_to_json(scores), indent=2) + "\n")
    return 0


# ---------------------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------------------
def _add_batch(sub) -> None:
    from core.batch import add_batch_parser  # the cohort command lives with its engine

    add_batch_parser(sub)


COMMANDS: list[Callable] = [_add_info, _add_atlas_from_parts, _add_segment, _add_evaluate, _add_render,
                            _add_validate, _add_batch]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="atlasseg",
        description="Atlas-based mesh segmentation: ICP + thin-plate spline + label transfer.",
    )
    from core import __version__

    ap.add_argument("--version", action="version", version=f"atlasseg {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for add in COMMANDS:
        add(sub)
    return ap


def _one_line_warnings(message, category, filename, lineno, file=None, line=None):
    print(f"atlasseg: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.showwarning = _one_line_warnings
    np.seterr(all="ignore")
    try:
        return int(args.func(args) or 0)
    except AtlassegError as exc:
        print(f"atlasseg: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("atlasseg: interrupted; no partial output was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except MemoryError:
        print("atlasseg: error: out of memory; use fewer control points or smaller meshes", file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:
        print(f"atlasseg: error: {exc.filename or ''}: {exc.strerror or exc}".replace(": : ", ": "), file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
