"""``atlasseg evaluate-landmarks``, and the atlas arguments of ``segment`` (several atlases,
a folder or a list file)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from atlasseg.core.errors import AtlassegError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate-landmarks",
        help="landmark errors of PRED against TRUTH: mean, median, 90th percentile, max, per landmark",
        description="Match the landmarks of PRED and TRUTH (.mrk.json, .fcsv or label,x,y,z .csv) by "
        "label, or by order when they have no labels, and report the distances (file units, mm).",
    )
    p.add_argument("predicted", metavar="PRED")
    p.add_argument("truth", metavar="TRUTH")
    p.add_argument("--csv", metavar="OUT", help="write the per-landmark table as CSV")
    p.add_argument("--json", metavar="OUT", help="write the summary and the table as JSON")
    p.set_defaults(func=_cmd_evaluate_landmarks)


def error_table(ev) -> list[dict]:
    """Per-landmark rows: label, error, dx, dy, dz (prediction minus truth)."""
    return [
        {"label": lab, "error": float(e), "dx": float(v[0]), "dy": float(v[1]), "dz": float(v[2])}
        for lab, e, v in zip(ev.labels, ev.errors, ev.vectors)
    ]


def format_landmark_errors(ev) -> str:
    lines = [f"{'landmark':<24} {'error':>9}"]
    lines += [f"{lab:<24} {e:9.4f}" for lab, e in zip(ev.labels, ev.errors)]
    lines.append("")
    lines.append(
        f"{len(ev.errors)} landmarks matched by {ev.matched_by}: mean {ev.mean:.4f}, median "
        f"{ev.median:.4f}, p90 {ev.p90:.4f}, max {ev.max:.4f}"
    )
    if ev.unmatched_pred or ev.unmatched_truth:
        lines.append(
            f"unmatched: {len(ev.unmatched_pred)} predicted ({', '.join(ev.unmatched_pred[:8])}), "
            f"{len(ev.unmatched_truth)} true ({', '.join(ev.unmatched_truth[:8])})"
        )
    if getattr(ev, "missing", ()):
        lines.append(f"skipped: {len(ev.missing)} missing (not placed) ({', '.join(ev.missing[:8])})")
    return "\n".join(lines)


def _cmd_evaluate_landmarks(args) -> int:
    from atlasseg.core.io import check_writable, write_text_atomic
    from atlasseg.core.io.markups import read_landmarks
    from atlasseg.core.landmarks import evaluate_landmarks

    for out in (args.csv, args.json):
        if out:
            check_writable(out)
    ev = evaluate_landmarks(read_landmarks(args.predicted), read_landmarks(args.truth))
    print(format_landmark_errors(ev))
    rows = error_table(ev)
    if args.csv:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=["label", "error", "dx", "dy", "dz"], lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
        write_text_atomic(args.csv, buf.getvalue())
    if args.json:
        write_text_atomic(args.json, json.dumps({**ev.summary(), "per_landmark": rows}, indent=2) + "\n")
    return 0


# ---------------------------------------------------------------------------------------
# several atlases on the command line
# ---------------------------------------------------------------------------------------
def expand_atlases(items: list[str]) -> list[Path]:
    """Atlas paths from ``ATLAS [ATLAS ...]``: a mesh file, ``default`` (the bundled atlas),
    a folder (its mesh files, sorted) or a list file (one path per line, ``#`` comments,
    relative to the list's folder)."""
    from atlasseg.core.bundled import resolve_atlas
    from atlasseg.core.io import READ_FORMATS

    out: list[Path] = []
    for item in items:
        p = resolve_atlas(item)
        if p.is_dir():
            found = sorted(
                q
                for q in p.iterdir()
                if q.suffix.lower() in READ_FORMATS and not q.name.startswith(".") and q.is_file()
            )
            if not found:
                raise AtlassegError(f"{p}: the atlas folder holds no mesh file ({', '.join(READ_FORMATS)})")
            out.extend(found)
        elif p.suffix.lower() in READ_FORMATS or not p.exists():
            out.append(p)
        else:
            try:
                lines = p.read_text(encoding="utf-8").splitlines()
            except (OSError, UnicodeDecodeError) as exc:
                raise AtlassegError(f"{p}: not a mesh and not a readable atlas list ({exc})") from None
            listed = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
            if not listed:
                raise AtlassegError(f"{p}: the atlas list is empty")
            for ln in listed:
                q = Path(ln)
                out.append(q if q.is_absolute() else p.parent / q)
    names = [str(q) for q in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise AtlassegError(f"atlas given twice: {dup[0]}")
    return out


def atlas_names(paths: list[Path]) -> list[str]:
    """Short unique names (file stems; the path where stems repeat)."""
    stems = [p.name.split(".")[0] for p in paths]
    return [s if stems.count(s) == 1 else str(p) for s, p in zip(stems, paths)]
