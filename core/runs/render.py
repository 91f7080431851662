"""Offscreen PNG rendering of labelled meshes and of montages (pyvista, no Qt): the stages
of one run (:func:`render_stages`) and the cases of a batch, both by :func:`render_montage`.

Without a display the render window falls back to EGL/OSMesa, so this works headless.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from atlasseg.core.errors import AtlassegError
from atlasseg.core.io import atomic_write, read_mesh
from atlasseg.core.mesh import LabelledMesh

# files written by `atlasseg segment --stages-dir`, in montage order
STAGE_FILES = (
    ("atlas_input.vtp", "atlas (input)"),
    ("atlas_rigid.vtp", "atlas after rigid ICP"),
    ("atlas_elastic.vtp", "atlas after elastic TPS"),
    ("patient_none.vtp", "labels: no registration"),
    ("patient_rigid.vtp", "labels: rigid only"),
    ("patient_elastic.vtp", "labels: elastic (plain FNN)"),
    ("patient_final.vtp", "labels: final"),
)


def _headless_setup() -> None:
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def view_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, view direction, up) from principal axes: look along the axis of least
    spread (a lateral view of a skull), with the axis of most spread up."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points[:: max(1, len(points) // 20000)] - c, full_matrices=False)
    return c, vt[2], vt[0]


ATLAS_VIEW = (np.array([1.0, -0.35, 0.15]), np.array([0.0, 0.0, 1.0]))  # left-lateral-anterior


LABEL_FRAME_TILT_DEG = 38.2


def anatomical_rotation(mesh: LabelledMesh) -> np.ndarray | None:
    """The rotation from the atlas frame (+x left, +y posterior, +z superior) to the mesh's
    frame, read off its labels: left-minus-right centroids of the paired bones give +x and
    the skull-cap bones (parietal, frontal, occipital) against the rest give +z. None if
    the label names do not allow it."""
    if not mesh.has_labels or not len(mesh.table):
        return None
    pts, labels = mesh.points, mesh.labels
    assert labels is not None  # a LabelledMesh always holds labels
    left, right, cap = [], [], []
    for lab in mesh.table:
        name = lab.name.lower()
        sel = labels == lab.id
        if not sel.any():
            continue
        c = pts[sel].mean(axis=0)
        if name.startswith("left "):
            left.append(c)
        elif name.startswith("right "):
            right.append(c)
        if any(k in name for k in ("parietal", "frontal", "occipital")):
            cap.append(pts[sel])
    if not left or not right or not cap:
        return None
    x = np.mean(left, axis=0) - np.mean(right, axis=0)
    if np.linalg.norm(x) == 0:
        return None
    x /= np.linalg.norm(x)
    z = np.concatenate(cap).mean(axis=0) - pts[labels > 0].mean(axis=0)
    z -= x * (z @ x)
    if np.linalg.norm(z) == 0:
        return None
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    # the cap-minus-mean direction leans back by LABEL_FRAME_TILT_DEG in the atlas frame
    # (measured on the bundled BodyParts3D atlas); undo that lean
    t = np.radians(LABEL_FRAME_TILT_DEG)
    tilt = np.array([[1, 0, 0], [0, np.cos(t), np.sin(t)], [0, -np.sin(t), np.cos(t)]])
    return np.stack([x, y, z], axis=1) @ tilt.T


def _set_camera(
    plotter,
    points: np.ndarray,
    anatomical: bool,
    rotation: np.ndarray | None = None,
    zoom: float = 1.25,
) -> None:
    """Frame (n, 3) ``points``: the atlas frame's view (rotated by the (3, 3) ``rotation``
    into the patient frame when given), or a principal-axis view."""
    if anatomical or rotation is not None:
        view, up = ATLAS_VIEW
        if rotation is not None:
            view, up = rotation @ view, rotation @ up
        plotter.view_vector(tuple(view), viewup=tuple(up))
    else:
        _c, view, up = view_axes(points)
        plotter.view_vector(view, viewup=up)
    plotter.reset_camera()
    plotter.camera.zoom(zoom)


def _add(plotter, mesh: LabelledMesh, *, opacity: float = 1.0, color=None):
    poly = mesh.to_pyvista()
    if color is None and mesh.has_labels:
        poly.point_data["rgb"] = mesh.vertex_colors()
        plotter.add_mesh(poly, scalars="rgb", rgb=True, smooth_shading=True, opacity=opacity)
    else:
        plotter.add_mesh(poly, color=color or (0.85, 0.83, 0.78), smooth_shading=True, opacity=opacity)


def render_mesh(
    mesh: LabelledMesh,
    path: str | os.PathLike,
    *,
    size=(1000, 800),
    title: str | None = None,
    anatomical: bool | None = None,
) -> Path:
    """Render ``mesh`` coloured by its labels to a PNG, atomically.

    ``anatomical``: True uses the atlas frame's left-lateral view (+x left, +z up) as is;
    False a principal-axis view; None (default) orients that view by the mesh's own bone
    labels (:func:`anatomical_rotation`), falling back to principal axes.
    """
    _headless_setup()
    import pyvista as pv

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise AtlassegError(f"cannot write {path}: the output must be a .png file")
    rotation = None
    if anatomical is None:
        rotation = anatomical_rotation(mesh)
        anatomical = False
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    try:
        plotter.set_background("white")
        _add(plotter, mesh)
        if title:
            plotter.add_text(title, font_size=12, color="black")
        _set_camera(plotter, mesh.points, anatomical, rotation)
        with atomic_write(path) as tmp:
            plotter.screenshot(str(tmp))
    finally:
        plotter.close()
    return path


@dataclass(frozen=True, eq=False)
class Panel:
    """One panel of :func:`render_montage`.

    Attributes
    ----------
    title : str
    mesh : LabelledMesh, a mesh file or None
        A file is read when its panel is drawn (a montage of many cases holds one mesh at a
        time). Without a mesh, or when the file cannot be read, the panel shows its title
        (in red with ``note`` below it when there is a note).
    note : str
    backdrop : LabelledMesh or None
        Drawn light grey and translucent behind ``mesh``.
    anatomical : bool
        The atlas frame's lateral view, else principal axes (``rotation`` implies the
        former, rotated into the patient's frame: see :func:`_set_camera`).
    rotation : (3, 3) float or None
    frame : (k, 3) float or None
        The points the camera frames (default: the mesh's).
    """

    title: str
    mesh: Any = None
    note: str = ""
    backdrop: LabelledMesh | None = None
    anatomical: bool = False
    rotation: np.ndarray | None = None
    frame: np.ndarray | None = None


def _draw_panel(plotter, p: Panel, *, title_size: int, note_size: int, zoom: float) -> None:
    mesh = p.mesh
    if mesh is not None and not isinstance(mesh, LabelledMesh):
        try:
            mesh = read_mesh(mesh)
        except (AtlassegError, OSError):
            mesh = None
    if mesh is None:
        text, color = (f"{p.title}\n{p.note}", "red") if p.note else (p.title, "black")
        plotter.add_text(text, font_size=note_size, color=color, position="upper_left")
        return
    if p.backdrop is not None:
        _add(plotter, p.backdrop, color=(0.8, 0.8, 0.8), opacity=0.35)
    _add(plotter, mesh)
    plotter.add_text(p.title, font_size=title_size, color="black", position="upper_left")
    frame = np.asarray(mesh.points) if p.frame is None else p.frame
    _set_camera(plotter, frame, p.anatomical, p.rotation, zoom=zoom)


def render_montage(
    panels: Sequence[Panel],
    path: str | os.PathLike,
    *,
    panel=(520, 440),
    cols: int | None = None,
    title_size: int = 10,
    note_size: int = 9,
    zoom: float = 1.25,
    white_blanks: bool = True,
) -> Path:
    """A grid of panels (:class:`Panel`) on white, written to the PNG ``path`` atomically.

    ``panel`` is one panel's (width, height) in pixels; ``cols`` the columns (default
    ``ceil(sqrt(n))``, at most 6); ``zoom`` the camera zoom after framing;
    ``white_blanks`` paints the grid's unused cells white too (else the theme's background).
    """
    _headless_setup()
    import pyvista as pv

    if not panels:
        raise AtlassegError("nothing to show in the montage")
    n = len(panels)
    cols = cols or min(6, max(1, math.ceil(math.sqrt(n))))
    rows = math.ceil(n / cols)
    plotter = pv.Plotter(
        off_screen=True,
        shape=(rows, cols),
        window_size=[panel[0] * cols, panel[1] * rows],
        border=False,
    )
    try:
        for i in range(rows * cols):
            if i >= n and not white_blanks:
                break
            plotter.subplot(i // cols, i % cols)
            plotter.set_background("white")
            if i < n:
                _draw_panel(plotter, panels[i], title_size=title_size, note_size=note_size, zoom=zoom)
        path = Path(path)
        with atomic_write(path) as tmp:
            plotter.screenshot(str(tmp))
    finally:
        plotter.close()
    return path


def render_stages(stages_dir: str | os.PathLike, path: str | os.PathLike, *, panel=(520, 440)) -> Path:
    """A montage PNG of the stage files in ``stages_dir`` (see ``STAGE_FILES``): the atlas
    as loaded in its own frame, every later stage over the patient in its frame."""
    stages_dir = Path(stages_dir)
    present = [(stages_dir / f, t) for f, t in STAGE_FILES if (stages_dir / f).exists()]
    if not present:
        raise AtlassegError(f"{stages_dir}: no stage files (run 'atlasseg segment --stages-dir')")
    meshes = [(read_mesh(p), t, p.name) for p, t in present]
    patient = next((m for m, _, n in meshes if n.startswith("patient")), None)
    by_name = {n: m for m, _, n in meshes}
    rotation = None
    if "atlas_input.vtp" in by_name and "atlas_rigid.vtp" in by_name:
        from atlasseg.core.registration.rigid import similarity_from_correspondences

        # the rigid stage's rotation, recovered from the paired atlas vertices
        rotation, _, _ = similarity_from_correspondences(
            by_name["atlas_input.vtp"].points, by_name["atlas_rigid.vtp"].points, with_scale=True
        )
    panels = []
    for mesh, title, name in meshes:
        if name == "atlas_input.vtp" or patient is None:
            panels.append(Panel(title, mesh, anatomical=True))
            continue
        backdrop = patient if name.startswith("atlas") else None
        panels.append(Panel(title, mesh, backdrop=backdrop, rotation=rotation, frame=patient.points))
    return render_montage(panels, path, panel=panel, cols=4, white_blanks=False)


def render_any(source: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Render a mesh file, or a montage if ``source`` is a stages directory."""
    source = Path(source)
    if source.is_dir():
        return render_stages(source, path)
    return render_mesh(read_mesh(source), path)


def write_stage_files(
    stages_dir: str | os.PathLike,
    atlas: LabelledMesh,
    patient: LabelledMesh,
    stages: dict,
    final: LabelledMesh,
) -> list[Path]:
    """Write the stage meshes of a run into ``stages_dir`` (created if needed)."""
    stages_dir = Path(stages_dir)
    from atlasseg.core.io import write_mesh

    try:
        stages_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AtlassegError(f"cannot create {stages_dir}: {exc.strerror}") from None
    out = []
    atlas_points = {
        "input": "atlas_input.vtp",
        "rigid": "atlas_rigid.vtp",
        "elastic": "atlas_elastic.vtp",
    }
    patient_labels = {
        "input": "patient_none.vtp",
        "rigid": "patient_rigid.vtp",
        "elastic": "patient_elastic.vtp",
    }
    for stage, fname in atlas_points.items():
        if stage in stages:
            out.append(write_mesh(atlas.with_points(stages[stage].atlas_points), stages_dir / fname))
    for stage, fname in patient_labels.items():
        if stage in stages:
            out.append(
                write_mesh(
                    patient.with_labels(stages[stage].patient_labels, atlas.table),
                    stages_dir / fname,
                )
            )
    out.append(write_mesh(final, stages_dir / "patient_final.vtp"))
    return out


def stage_titles() -> Sequence[str]:
    return [t for _, t in STAGE_FILES]
