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


def subdivide(points, faces):
    """Each triangle split into four at its edge midpoints: (points (n + e, 3), faces (4m, 3))."""
    import numpy as np

    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uk, inv = np.unique(e[:, 0] * len(p) + e[:, 1], return_inverse=True)
    a, b = np.divmod(uk, len(p))
    m = len(p) + inv.reshape(3, -1).T  # midpoints of the edges 01, 12, 20 of each face
    v0, v1, v2, m01, m12, m20 = f[:, 0], f[:, 1], f[:, 2], m[:, 0], m[:, 1], m[:, 2]
    new = np.vstack([np.c_[v0, m01, m20], np.c_[v1, m12, m01], np.c_[v2, m20, m12], np.c_[m01, m12, m20]])
    return np.vstack([p, 0.5 * (p[a] + p[b])]), new
