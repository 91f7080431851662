"""``atlasseg atlas-from-parts``: a labelled atlas from one surface per structure."""

from __future__ import annotations

from atlasseg.core.cli.common import (
    AtlassegError,
    ProgressPrinter,
    check_labelled_output,
    expand_patterns,
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "atlas-from-parts",
        help="build a labelled atlas from one mesh per structure",
        description="Build a labelled atlas from one closed surface per structure "
        "(BodyParts3D, Slicer segment exports). Parts with the same name share a label.",
    )
    p.add_argument("parts", nargs="+", metavar="PART", help="part meshes (globs allowed)")
    p.add_argument("-o", "--output", required=True, metavar="ATLAS", help="output atlas (.vtp/.vtk/.ply)")
    p.add_argument("--names", metavar="CSV", help="CSV of file,name[,colour] (a header row is optional)")
    p.add_argument(
        "--surface",
        choices=("concat", "union"),
        default="concat",
        help="concat: parts side by side; union: one isosurface-like surface (default: concat)",
    )
    p.add_argument("--target-points", type=int, metavar="N", help="approximate vertex count of the atlas")
    p.add_argument("--voxel-size", type=float, metavar="MM", help="grid spacing for --surface union")
    p.set_defaults(func=_cmd_atlas_from_parts)


def _cmd_atlas_from_parts(args) -> int:
    from atlasseg.core.io import write_mesh
    from atlasseg.core.labels.parts import iter_atlas_from_parts, load_parts, read_names_csv
    from atlasseg.core.progress import run_to_end

    check_labelled_output(args.output)
    if args.target_points is not None and args.target_points < 100:
        raise AtlassegError("--target-points must be at least 100")
    names = read_names_csv(args.names) if args.names else None
    parts = load_parts(expand_patterns(args.parts), names)
    printer = ProgressPrinter()
    atlas = run_to_end(
        iter_atlas_from_parts(
            parts,
            surface=args.surface,
            target_points=args.target_points,
            voxel_size=args.voxel_size,
        ),
        printer,
    )
    write_mesh(atlas, args.output, color_table=True)
    print(f"wrote {args.output}: {atlas.n_points} points, {atlas.n_faces} faces, {len(atlas.table)} labels")
    return 0
