"""Shared benchmark helpers: the bundled atlas, synthetic cases, table formatting."""

from __future__ import annotations

import functools
import os
import resource
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ATLASSEG_SHARED", ROOT.parent / "shared")) / "data"


@functools.lru_cache(maxsize=1)
def atlas():
    from atlasseg.core.io import read_mesh

    return read_mesh(ROOT / "resources" / "skull_atlas.vtp", require_labels=True)


def table(headers, rows) -> str:
    """A markdown table."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    out = ["| " + " | ".join(c.ljust(w) for c, w in zip(cells[0], widths)) + " |",
           "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |" for r in cells[1:]]
    return "\n".join(out)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
