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
    out = [
        "| " + " | ".join(c.ljust(w) for c, w in zip(cells[0], widths)) + " |",
        "|" + "|".join("-" * (w + 2) for w in widths) + "|",
    ]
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


MOUSE = SHARED / "mouse-ct"


def mouse_surfaces(outdir: Path, strains) -> list[tuple[Path, int]]:
    """(VTP path, vertex count) of each strain's bone surface at threshold 40 of its micro-CT
    (``../shared/data/mouse-ct``; inner cortex, ossicles and specks kept, as real CT
    surfaces have them), written to ``outdir``. The first strain is labelled by octant of
    its principal frame, a stand-in atlas; the others have no labels."""
    import numpy as np
    import pyvista as pv

    from atlasseg.core.io import write_mesh
    from atlasseg.core.mesh import LabelledMesh, LabelTable

    out = []
    for i, strain in enumerate(strains):
        surf = pv.read(MOUSE / f"{strain}.nii.gz").contour([40]).triangulate()
        pts, faces = np.asarray(surf.points, dtype=np.float64), surf.faces.reshape(-1, 4)[:, 1:]
        labels, table_ = None, LabelTable()
        if i == 0:
            c = pts - pts.mean(0)
            axes = np.linalg.eigh(c.T @ c)[1]
            labels = (((c @ axes > 0) * [1, 2, 4]).sum(1) + 1).astype(np.int32)
            table_ = LabelTable.from_arrays(range(1, 9), [f"octant {j}" for j in range(1, 9)])
        path = outdir / f"{strain}.vtp"
        write_mesh(LabelledMesh(pts, faces, labels, table_), path)
        out.append((path, len(pts)))
    return out
