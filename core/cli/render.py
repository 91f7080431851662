"""``atlasseg render``: PNG of a labelled mesh or a stages montage."""

from __future__ import annotations

from pathlib import Path

from atlasseg.core.errors import AtlassegError


def add_parser(sub) -> None:
    p = sub.add_parser("render", help="render a labelled mesh, or a stages dir as a montage, to PNG")
    p.add_argument("source", metavar="MESH|STAGES_DIR")
    p.add_argument("-o", "--output", required=True, metavar="PNG")
    p.set_defaults(func=_cmd_render)


def _cmd_render(args) -> int:
    from atlasseg.core.io import check_writable
    from atlasseg.core.runs.render import render_any

    check_writable(args.output)
    if not Path(args.output).suffix.lower() == ".png":
        raise AtlassegError(f"cannot write {args.output}: the output must be a .png file")
    render_any(args.source, args.output)
    print(f"wrote {args.output}")
    return 0
