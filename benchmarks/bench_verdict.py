"""Rigid verdict: does ``failed`` separate wrong fits from right ones?

The case set of ``tests/verdict_cases.py``: the bundled atlas against synthetic patients
(whole, cranium only, face only, cut at the maxilla, top cropped, with a head holder's bars,
a curved plate and rings that are not skull; synthetic CTs with a holder, a cradle, a table
and vertebrae, some with 6 mm slices) at the true pose and at the pose the registration
finds (right fits), and the same patients with the fit reversed, upside down, turned 90 deg,
the atlas mirrored, and other objects registered as the patient (wrong fits). A fit is right
or wrong by where the atlas lands (see ``tests.verdict_cases``), not by how it was made.

Prints the confusion table (right/wrong x ok/failed) and every case that the verdict gets
wrong. Run ``python -m benchmarks.bench_verdict`` (about 9 min at load 4 on 2 cores) or call
``run(quick=True)`` (one patient, a few parts, ~3 min).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common import atlas, table


def run(quick: bool = False) -> str:
    from tests.verdict_cases import BASE_SPECS, confusion, iter_cases

    t0 = time.perf_counter()
    if quick:
        kw = dict(
            base_specs=BASE_SPECS[:1],
            extra_specs=(),
            ct_specs=(),
            sample=False,
            parts=("whole", "cranium only, holder bars", "top cropped"),
            objects=("sphere", "torus"),
        )
    else:
        kw = {}
    cases = list(iter_cases(atlas(), **kw))
    counts = confusion(cases)
    rows = [
        ["right fit", counts[(True, False)], counts[(True, True)]],
        ["wrong fit", counts[(False, False)], counts[(False, True)]],
    ]
    out = [table(["", "ok", "failed"], rows), ""]
    unclear = [c for c in cases if c.right is None]
    out.append(
        f"{len(cases)} cases ({len(unclear)} unclear, left out), "
        f"{counts[(True, True)]} false alarms, {counts[(False, False)]} misses, "
        f"{time.perf_counter() - t0:.0f} s"
    )
    wrong = [c for c in cases if c.right is not None and c.right == c.failed]
    if wrong:
        out += [
            "",
            table(
                ["case", "right", "failed", "message"],
                [[c.name, c.right, c.failed, c.message[:120]] for c in wrong],
            ),
        ]
    kinds = sorted({c.kind for c in cases})
    out += [
        "",
        table(
            ["how the fit was made", "right", "wrong", "failed"],
            [
                [
                    k,
                    sum(c.right is True for c in cases if c.kind == k),
                    sum(c.right is False for c in cases if c.kind == k),
                    sum(c.failed for c in cases if c.kind == k),
                ]
                for k in kinds
            ],
        ),
    ]
    return "\n".join(out)


if __name__ == "__main__":
    quick = "--quick" in sys.argv[1:]
    print(run(quick=quick))
