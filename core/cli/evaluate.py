"""``atlasseg evaluate``: accuracy, Dice and boundary error against a truth."""

from __future__ import annotations

import json
import sys


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="accuracy, per-label Dice and boundary error against a truth")
    p.add_argument("predicted", metavar="PRED")
    p.add_argument("truth", metavar="TRUTH")
    p.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    p.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args) -> int:
    from atlasseg.core.io import read_mesh, write_text_atomic
    from atlasseg.core.runs.evaluate import evaluate_meshes, format_evaluation

    pred = read_mesh(args.predicted, require_labels=True)
    truth = read_mesh(args.truth, require_labels=True)
    if pred.n_points != truth.n_points:
        print(
            f"atlasseg: warning: {pred.n_points} vs {truth.n_points} vertices; comparing with the nearest truth vertex",
            file=sys.stderr,
        )
    ev = evaluate_meshes(pred, truth)
    print(format_evaluation(ev))
    if args.json:
        write_text_atomic(args.json, json.dumps(ev.to_dict(), indent=2) + "\n")
    return 0
