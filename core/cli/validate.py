"""``atlasseg validate``: accuracy on synthetic patients with known truth."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from atlasseg.core.cli.common import ProgressPrinter, add_threads_option, with_threads
from atlasseg.core.errors import AtlassegError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="accuracy on synthetic patients made from the atlas, with known truth",
        description="Make synthetic patients from ATLAS (new tessellation, smooth deformation, "
        "noise, missing parts, random pose and scale) and report the accuracy of each parameter "
        "set beside the ideal-registration ceiling, rigid-only and no-cleanup.",
    )
    p.add_argument("atlas", metavar="ATLAS")
    p.add_argument("--cases", type=int, default=6, help="number of synthetic patients (default 6)")
    p.add_argument(
        "--deform",
        type=float,
        default=0.08,
        help="deformation amplitude, fraction of the RMS radius (default 0.08)",
    )
    p.add_argument("--noise", type=float, default=0.002, help="noise sigma, fraction of the diagonal")
    p.add_argument("--scale-range", type=float, nargs=2, default=(0.7, 1.4), metavar=("LO", "HI"))
    p.add_argument(
        "--missing",
        default="none,mandible,top",
        help="comma list of missing-part modes to cycle through: none, mandible, top",
    )
    p.add_argument("--patient-points", type=int, help="vertices per synthetic patient (default 1.3x atlas)")
    p.add_argument("--params", metavar="grid.json", help="parameter sets: {name: config} or [config, ...]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="OUT", help="write every case score as JSON")
    p.add_argument("--save-cases", metavar="DIR", help="write each synthetic patient and its truth")
    p.add_argument(
        "--atlases",
        type=int,
        default=0,
        metavar="N",
        help="also fuse N perturbed copies of ATLAS (other 'individuals') on every case, beside "
        "the same copies one by one",
    )
    p.add_argument(
        "--atlas-deform",
        type=float,
        default=0.04,
        metavar="A",
        help="deformation of the perturbed atlases, fraction of the RMS radius (default 0.04)",
    )
    p.add_argument(
        "--landmarks",
        metavar="FILE",
        help="atlas landmarks for the landmark error (default: <atlas stem>.mrk.json beside ATLAS, if any)",
    )
    add_threads_option(p)
    p.set_defaults(func=with_threads(_cmd_validate))


def _cmd_validate(args) -> int:
    from atlasseg.core.io import read_mesh, write_mesh, write_text_atomic
    from atlasseg.core.runs.validate import (
        MISSING_MODES,
        CaseScore,
        default_specs,
        iter_validate,
        load_param_grid,
        make_case,
        scores_to_json,
        summarise,
    )

    missing = _check_args(args, MISSING_MODES)
    lo, hi = args.scale_range
    grid = load_param_grid(args.params)
    if args.atlases < 0 or args.atlases == 1:
        raise AtlassegError("--atlases must be 0 (off) or at least 2")
    specs = default_specs(
        args.cases,
        deform=args.deform,
        noise=args.noise,
        scale_range=(lo, hi),
        missing=missing,
        patient_points=args.patient_points,
        seed=args.seed,
    )
    _check_paths(args, specs)
    atlas = read_mesh(args.atlas, require_labels=True)
    from atlasseg.core.landmarks import atlas_anchors
    from atlasseg.core.runs.validate import perturbed_atlases

    anchors = atlas_anchors(atlas, args.atlas, args.landmarks)
    others = perturbed_atlases(atlas, args.atlases, args.atlas_deform, seed=args.seed + 1000)
    if args.save_cases:
        Path(args.save_cases).mkdir(parents=True, exist_ok=True)
        for spec in specs:
            case = make_case(atlas, spec)
            patient_path, truth_path = _case_files(args.save_cases, spec)
            write_mesh(case.patient, patient_path)
            write_mesh(case.patient.with_labels(case.truth, atlas.table), truth_path)
    scores = []
    printer = ProgressPrinter()
    from atlasseg.core.labels.groups import atlas_groups

    for item in iter_validate(
        atlas, specs, grid, anchors=anchors, atlases=others, groups=atlas_groups(atlas, args.atlas)
    ):
        if isinstance(item, CaseScore):
            scores.append(item)
            lm = item.extra.get("landmark_error")
            print(
                f"  {item.params_name}: {item.case}: accuracy {item.accuracy:.4f} "
                f"(ideal {item.ideal_accuracy:.4f}, rigid {item.rigid_accuracy:.4f}) {item.seconds:.1f} s"
                + (f", landmark error {lm:.4g}" if lm is not None else ""),
                file=sys.stderr,
            )
        else:
            printer(item)
    print(summarise(scores))
    if args.json:
        write_text_atomic(args.json, json.dumps(scores_to_json(scores), indent=2) + "\n")
    return 0


def _check_args(args, modes) -> list[str]:
    """Refuse, before any work, the options out of range; the --missing modes."""
    from atlasseg.core.fields import check_number
    from atlasseg.core.runs.params import MAX_SEED

    if args.cases < 1:
        raise AtlassegError("--cases must be at least 1")
    check_number(args.seed, "--seed", 0, MAX_SEED - 2000, integer=True)  # case and atlas seeds follow it
    missing = [m.strip() for m in args.missing.split(",") if m.strip()]
    bad = [m for m in missing if m not in modes]
    if bad or not missing:
        raise AtlassegError(f"--missing: unknown mode(s) {bad}; use {', '.join(modes)}")
    lo, hi = args.scale_range
    if not 0 < lo <= hi:
        raise AtlassegError("--scale-range needs 0 < LO <= HI")
    if not args.atlas_deform >= 0:
        raise AtlassegError("--atlas-deform must be >= 0")
    return missing


def _case_files(folder, spec) -> tuple[Path, Path]:
    """The ``--save-cases`` files of one case: its patient and its truth."""
    return Path(folder) / f"case{spec.seed}.vtp", Path(folder) / f"case{spec.seed}_truth.vtp"


def _check_paths(args, specs) -> None:
    """Refuse, before any work, an output (``--json``, the ``--save-cases`` files) that lands
    on an input (the atlas and its sidecars, ``--landmarks``, ``--params``) or on another."""
    from atlasseg.core.runs.output_guard import check_outputs, inputs_of

    outputs = [("--json", args.json)] if args.json else []
    if args.save_cases:
        for spec in specs:
            patient_path, truth_path = _case_files(args.save_cases, spec)
            outputs += [("saved case", patient_path), ("saved truth", truth_path)]
    check_outputs(inputs_of(args.atlas, args.landmarks, args.params), outputs)
