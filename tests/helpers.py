"""Test helpers: paths and small derived meshes (kept out of conftest so tests can import them).

Tests import shared code from here, never from another test module or from conftest.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from atlasseg.core.errors import MeshReadError, MeshValidationError
from atlasseg.core.io import read_mesh, write_mesh
from atlasseg.core.mesh import LabelledMesh

#: the repository (the checkout holding core/, app/, resources/, tests/)
ROOT = Path(__file__).resolve().parents[1]
RESOURCES = ROOT / "resources"
#: tests/data: small fixtures stored in the repository
DATA = ROOT / "tests" / "data"
#: ../shared/data (or $ATLASSEG_SHARED/data): large public data sets; tests that need them are
#: marked ``shared_data`` and skip, with that reason, when it is missing
SHARED = Path(os.environ.get("ATLASSEG_SHARED", ROOT.parent / "shared")) / "data"
PARTS_DIR = SHARED / "bodyparts3d-skull"
YAHOO_DIR = SHARED / "yahoo-skull"
MOUSE_DIR = SHARED / "mouse-ct"


def decimated_atlas(atlas: LabelledMesh, target_points: int) -> LabelledMesh:
    """Decimate ``atlas`` to about ``target_points`` vertices, labels by nearest old vertex."""
    import pyvista as pv
    from scipy.spatial import cKDTree

    poly = pv.PolyData(atlas.points, np.hstack([np.full((atlas.n_faces, 1), 3), atlas.faces]).ravel())
    reduction = max(0.0, 1.0 - target_points / atlas.n_points)
    small = poly.decimate(reduction) if reduction > 0 else poly
    pts = np.asarray(small.points, dtype=np.float64)
    faces = small.faces.reshape(-1, 4)[:, 1:]
    _, idx = cKDTree(atlas.points).query(pts)
    return LabelledMesh(pts, faces, atlas.labels[idx], atlas.table)


def submesh(mesh: LabelledMesh, keep: np.ndarray) -> LabelledMesh:
    """The faces of ``mesh`` whose three corners are all in ``keep`` ((n,) bool), compacted.

    Vertex order is kept; labels, table and point arrays follow the kept vertices.
    """
    keep = np.asarray(keep, dtype=bool)
    faces = mesh.faces[keep[mesh.faces].all(axis=1)]
    used = np.zeros(mesh.n_points, dtype=bool)
    used[faces.ravel()] = True
    new_id = np.cumsum(used) - 1
    pdata = {k: np.asarray(v)[used] for k, v in mesh.point_data.items()}
    return LabelledMesh(
        mesh.points[used],
        new_id[faces],
        mesh.labels[used],
        mesh.table,
        pdata,
        has_labels=mesh.has_labels,
    )


def bundled_atlas() -> LabelledMesh:
    return read_mesh(RESOURCES / "skull_atlas.vtp", require_labels=True)


def atlas_bones(atlas: LabelledMesh, names: list[str]) -> LabelledMesh:
    """The bones ``names`` (label names of the bundled atlas) as one mesh, labels kept."""
    ids = [lab.id for n in names for lab in atlas.table if lab.name == n]
    if len(ids) != len(names):
        raise KeyError(f"not all of {names} are labels of the atlas")
    return submesh(atlas, np.isin(atlas.labels, ids))


def largest_component(mesh: LabelledMesh) -> LabelledMesh:
    from atlasseg.core.graph import components

    n, comp = components(mesh.faces, mesh.n_points)
    if n <= 1:
        return mesh
    biggest = np.bincount(comp).argmax()
    return submesh(mesh, comp == biggest)


def two_bone_atlas(atlas: LabelledMesh | None = None) -> LabelledMesh:
    """Left parietal bone (label 1) and frontal bone (unlabelled), cut from the bundled atlas.

    Each bone is the largest connected piece of its label, the two kept apart (as two
    separate STL parts would be): the GUI tests' small editable mesh (~14k vertices).
    """
    from atlasseg.core.mesh import LabelTable

    atlas = atlas if atlas is not None else bundled_atlas()
    a = largest_component(atlas_bones(atlas, ["left parietal bone"]))
    b = largest_component(atlas_bones(atlas, ["frontal bone"]))
    pts = np.r_[a.points, b.points]
    faces = np.r_[a.faces, b.faces + a.n_points]
    labels = np.r_[np.full(a.n_points, 1, np.int32), np.zeros(b.n_points, np.int32)]
    table = LabelTable.from_arrays([1], ["left parietal bone"], [(40, 90, 230)])
    return LabelledMesh(pts, faces, labels, table)


#: cranium bones of the bundled atlas; the mandible is kept apart
CRANIUM_BONES = [
    "frontal bone",
    "occipital bone",
    "sphenoid bone",
    "right temporal bone",
    "left temporal bone",
    "right parietal bone",
    "left parietal bone",
    "right zygomatic bone",
    "left zygomatic bone",
    "right maxilla",
    "left maxilla",
]


def skull_points(
    atlas: LabelledMesh | None = None, fraction: float = 0.25, seed: int = 7
) -> tuple[np.ndarray, np.ndarray]:
    """``(points (n,3), is_mandible (n,) bool)``: a random ``fraction`` of the vertices of the
    bundled atlas's cranium bones and mandible (mm), the repo's stand-in for test_rigid's
    BodyParts3D skull."""
    atlas = atlas if atlas is not None else bundled_atlas()
    by_name = {lab.name: lab.id for lab in atlas.table}
    cranium = np.isin(atlas.labels, [by_name[n] for n in CRANIUM_BONES])
    mandible = atlas.labels == by_name["mandible"]
    idx = np.flatnonzero(cranium | mandible)
    idx = np.sort(np.random.default_rng(seed).choice(idx, int(len(idx) * fraction), replace=False))
    return atlas.points[idx], mandible[idx]


#: the bundled atlas's stand-ins for test_transfer's five BodyParts3D parts (frontal bone,
#: mandible, hyoid, zygomatic bones), labelled 1..5 in this order: bones that touch none of
#: the others. The atlas has no hyoid (the vomer takes its place), and at its resolution the
#: zygomatic arches lie within the transfer cutoff of the mandible's coronoid processes, so
#: the occipital bone and a nasal concha replace them.
TRANSFER_BONES = (
    "frontal bone",
    "mandible",
    "vomer",
    "occipital bone",
    "right inferior nasal concha",
)


def parts_atlas_and_patient(parts: list[LabelledMesh], *, reduction: float = 0.5, jitter: float = 0.05, seed: int = 7):
    """A labelled atlas and a patient with known labels from separate parts (meshes).

    The atlas is each part decimated on its own by ``reduction`` (so its labels are exact);
    the patient is the parts at full resolution, jittered by N(0, ``jitter``) so that no
    vertex coincides with an atlas vertex. Part ``i`` gets label ``i + 1``.

    Returns
    -------
    atlas_points : (a, 3) float64
    atlas_labels : (a,) int32
    patient_points : (n, 3) float64
    patient_faces : (m, 3) int64
    truth : (n,) int32
    """
    import pyvista as pv

    sp, sl, tp, tf, tl = [], [], [], [], []
    offset = 0
    for label, mesh in enumerate(parts, start=1):
        poly = pv.PolyData(mesh.points, np.hstack([np.full((mesh.n_faces, 1), 3), mesh.faces]).ravel())
        pts = np.asarray(poly.decimate(reduction).points, dtype=np.float64)
        sp.append(pts)
        sl.append(np.full(len(pts), label, dtype=np.int32))
        tp.append(mesh.points)
        tf.append(mesh.faces + offset)
        tl.append(np.full(mesh.n_points, label, dtype=np.int32))
        offset += mesh.n_points
    patient = np.vstack(tp) + np.random.default_rng(seed).normal(scale=jitter, size=(offset, 3))
    return (
        np.vstack(sp),
        np.concatenate(sl),
        patient,
        np.vstack(tf).astype(np.int64),
        np.concatenate(tl),
    )


def transfer_bones(atlas: LabelledMesh | None = None):
    """:func:`parts_atlas_and_patient` of the bundled atlas's :data:`TRANSFER_BONES` (each
    bone cut out on its own): the in-repo stand-in for test_transfer's BodyParts3D parts."""
    atlas = atlas if atlas is not None else bundled_atlas()
    return parts_atlas_and_patient([atlas_bones(atlas, [name]) for name in TRANSFER_BONES])


# ---------------------------------------------------------------------------------------
# bad input files (test_io, test_cli_basic): each must give an AtlassegError naming the file
# ---------------------------------------------------------------------------------------
def ascii_ply(points, faces, labels=None, comments=(), extra=None) -> str:
    lines = ["ply", "format ascii 1.0", *[f"comment {c}" for c in comments]]
    lines += [
        f"element vertex {len(points)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if labels is not None:
        lines.append("property int label")
    for key in extra or {}:
        lines.append(f"property float {key}")
    lines += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    for i, p in enumerate(points):
        row = [repr(float(c)) for c in p]
        if labels is not None:
            row.append(str(int(labels[i])))
        for arr in (extra or {}).values():
            row.append(repr(float(arr[i])))
        lines.append(" ".join(row))
    for f in faces:
        lines.append(f"{len(f)} " + " ".join(str(int(i)) for i in f))
    return "\n".join(lines) + "\n"


def tetra_grid():
    import pyvista as pv

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    cells = np.array([4, 0, 1, 2, 3, 4, 1, 2, 3, 4])
    return pv.UnstructuredGrid(cells, np.array([10, 10], dtype=np.uint8), pts)


def make_bad_input(kind: str, tmp_path: Path, bones_dir: Path) -> Path:
    """Write one bad input file; return its path."""
    stl = (bones_dir / "FMA53647.stl").read_bytes()
    tri = "0 0 0\n1 0 0\n0 1 0\n"
    makers = {
        "missing": ("missing.stl", None),
        "empty": ("empty.ply", b""),
        "unknown_ext": ("mesh.xyz", b"1 2 3\n"),
        "truncated_stl": ("trunc.stl", stl[: len(stl) - 77]),
        "short_stl": ("short.stl", stl[:40]),
        "garbage_ply": (
            "garbage.ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty flot x\nend_header\n",
        ),
        "truncated_ply": ("trunc.ply", None),
        "not_ply": ("fake.ply", b"hello world, not a mesh\n"),
        "nan_ply": (
            "nan.ply",
            ascii_ply(np.array([[0, 0, 0], [1, np.nan, 0], [0, 1, 0]]), [[0, 1, 2]]).encode(),
        ),
        "inf_off": ("inf.off", b"OFF\n3 1 0\n0 0 0\n1 inf 0\n0 1 0\n3 0 1 2\n"),
        "nan_obj": ("nan.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n"),
        "cloud_ply": ("cloud.ply", ascii_ply(np.eye(3), []).encode()),
        "cloud_off": ("cloud.off", ("OFF\n3 0 0\n" + tri).encode()),
        "cloud_ply_binary": (
            "cloudb.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
            b"property float y\nproperty float z\nelement face 0\n"
            b"property list uchar int vertex_indices\nend_header\n" + np.eye(3, dtype="<f4").tobytes(),
        ),
        "nan_stl_ascii": (
            "nan.stl",
            b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 nan 0\n"
            b"vertex 0 1 0\nendloop\nendfacet\nendsolid x\n",
        ),
        "cloud_obj": ("cloud.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
        "cloud_vtp": ("cloud.vtp", None),
        "volume_vtk": ("tets.vtk", None),
        "corrupt_vtp": ("corrupt.vtp", None),
        "not_vtk": ("notvtk.vtk", b"hello\n"),
        "bad_index_off": ("idx.off", ("OFF\n3 1 0\n" + tri + "3 0 1 7\n").encode()),
        "truncated_off": ("trunc.off", (b"OFF\n3 1 0\n0 0 0\n1 0\n")),
        "binary_junk_off": ("junk.off", b"\xff\xfe\x00OFF"),
    }
    name, content = makers[kind]
    path = tmp_path / name
    if kind == "truncated_ply":
        mesh = read_mesh(bones_dir / "FMA53647.stl")
        write_mesh(mesh, tmp_path / "full.ply", color_table=False)
        data = (tmp_path / "full.ply").read_bytes()
        path.write_bytes(data[: len(data) - 100])
    elif kind == "cloud_vtp":
        import pyvista as pv

        pv.PolyData(np.eye(3) * 5).save(path)  # vertex cells only
    elif kind == "volume_vtk":
        tetra_grid().save(path, binary=False)
    elif kind == "corrupt_vtp":
        mesh = read_mesh(bones_dir / "FMA53647.stl")
        write_mesh(mesh, tmp_path / "full.vtp")
        data = (tmp_path / "full.vtp").read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif content is not None:
        path.write_bytes(content)
    return path


BAD_INPUTS = {
    "missing": (MeshReadError, "no such file"),
    "empty": (MeshReadError, "empty"),
    "unknown_ext": (MeshReadError, "unknown mesh format"),
    "truncated_stl": (MeshReadError, "truncated"),
    "short_stl": (MeshReadError, "truncated"),
    "garbage_ply": (MeshReadError, "garbage.ply"),
    "truncated_ply": (MeshReadError, "truncated"),
    "not_ply": (MeshReadError, "not a PLY"),
    "nan_ply": (MeshValidationError, "NaN or infinite"),
    "inf_off": (MeshValidationError, "NaN or infinite"),
    "nan_obj": (MeshValidationError, "NaN or infinite"),
    "cloud_ply": (MeshValidationError, "no faces"),
    "cloud_off": (MeshValidationError, "no faces"),
    "cloud_ply_binary": (MeshValidationError, "no faces"),
    "nan_stl_ascii": (MeshValidationError, "NaN or infinite"),
    "cloud_obj": (MeshValidationError, "no faces"),
    "cloud_vtp": (MeshValidationError, "no faces"),
    "volume_vtk": (MeshValidationError, "not a surface"),
    "corrupt_vtp": (MeshReadError, "corrupt"),
    "not_vtk": (MeshReadError, "not a legacy VTK"),
    "bad_index_off": (MeshValidationError, "out of range"),
    "truncated_off": (MeshReadError, "truncated"),
    "binary_junk_off": (MeshReadError, "junk.off"),
}


# ---------------------------------------------------------------------------------------
# screenshots: which label colours are visible (GUI and render tests)
# ---------------------------------------------------------------------------------------
def label_pixels(img: np.ndarray, colors, *, cos_min: float = 0.9985, min_value: int = 40) -> dict:
    """{colour index: pixel count} of pixels whose RGB direction matches that colour best."""
    px = img[..., :3].reshape(-1, 3).astype(float)
    bright = px.max(axis=1) >= min_value
    px = px[bright]
    cols = np.asarray(colors, dtype=float)
    pn = px / np.linalg.norm(px, axis=1, keepdims=True)
    cn = cols / np.linalg.norm(cols, axis=1, keepdims=True)
    cos = pn @ cn.T
    best = cos.argmax(axis=1)
    ok = cos[np.arange(len(px)), best] >= cos_min
    ids, counts = np.unique(best[ok], return_counts=True)
    return dict(zip(ids.tolist(), counts.tolist()))


def distinctive(table, labels, n=6):
    """The ``n`` most frequent labels whose colours are not grey-ish (for the probes)."""
    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    out = []
    for lid in ids[np.argsort(-counts)]:
        c = np.array(table.get(int(lid)).color, dtype=float)
        if c.max() - c.min() > 60:
            out.append(int(lid))
        if len(out) == n:
            break
    return out


def run_cli(*args, cwd=None, timeout: int = 240) -> subprocess.CompletedProcess:
    """``python -m atlasseg ARGS`` in a subprocess (off-screen rendering), output captured."""
    env = dict(os.environ, PYVISTA_OFF_SCREEN="true")
    return subprocess.run(
        [sys.executable, "-m", "atlasseg", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd or ROOT,
        env=env,
        timeout=timeout,
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """The CLI failed as a user should see it: exit 2, one ``atlasseg: error:`` line naming
    every needle, no traceback. Returns the line."""
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("atlasseg: error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def labelled_ball(n_theta: int = 8, n_phi: int = 12, scale: float = 10.0) -> LabelledMesh:
    """A small closed UV sphere, its upper half label 1 and its lower half label 2."""
    import pyvista as pv

    from atlasseg.core.mesh import Label, LabelledMesh, LabelTable

    poly = pv.Sphere(radius=scale, theta_resolution=n_phi, phi_resolution=n_theta).triangulate()
    pts = np.asarray(poly.points, dtype=np.float64)
    faces = np.asarray(poly.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    labels = np.where(pts[:, 2] >= 0, 1, 2).astype(np.int32)
    table = LabelTable([Label(1, "top", (200, 0, 0)), Label(2, "bottom", (0, 200, 0))])
    return LabelledMesh(pts, faces, labels, table)
