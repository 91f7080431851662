"""The F1 help: the paper's workflow in five steps, each with a picture, then the editor's
tools and keys.

The pictures live in ``resources/help/`` and are rendered from the bundled atlas and sample
patient by ``python -m atlasseg.app.help [OUT_DIR]`` (:func:`render_pictures`; offscreen,
needs a display or OSMesa, about half a minute: it runs one fast segmentation).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

#: (file name, title, text) of the five workflow steps
STEPS: tuple[tuple[str, str, str], ...] = (
    (
        "step1_paint.png",
        "1. Paint the atlas",
        "<b>Edit atlas</b> workspace (Ctrl+1). Open a skull mesh (or <i>Paint a new atlas</i> on the start "
        "screen: the nine default bones are added). Pick a bone in the label table (1-9), then flood "
        "(F: click) or brush (B: drag) it on the mesh. The reference panel shows the bone on the bundled "
        "atlas, seen from your camera. Brush and radius are in the mesh's own units, about 2 % of its size "
        "by default; [ and ] change them.",
    ),
    (
        "step2_coverage.png",
        "2. Check the coverage",
        "Every vertex should carry a bone. The label table shows the labelled share and each bone's area; "
        "hide the labelled bones (Show column) or use <i>Fill</i> (G) to close unlabelled gaps (magenta "
        "here). Save (Ctrl+S): the atlas file keeps the labels, their table and any merged groups "
        "(Edit ▸ Group into the paper's 6 groups; Split undoes a group, also after reopening).",
    ),
    (
        "step3_segment.png",
        "3. Segment a patient",
        "<b>Segment</b> workspace (Ctrl+2). Choose the atlas and the patient (each is shown framed in its "
        "own view), a preset, and Run (F5). The stages appear as they finish: rigid (ICP), elastic (thin-"
        "plate spline), labels. <i>Advanced parameters</i> opens every setting; Cancel (Shift+F5) keeps the "
        "previous result.",
    ),
    (
        "step4_review.png",
        "4. Review the result",
        "<b>Review</b> workspace (Ctrl+3) opens by itself when the run ends: the labelled patient fills the "
        "3-D view. Colour it by confidence (here), distance, <i>uncertain</i> vertices (label confidence "
        "below the threshold; the run info counts the same ones) or, with a ground truth loaded, the wrong "
        "vertices. Click a label in the table to focus on it.",
    ),
    (
        "step5_correct.png",
        "5. Correct and export",
        "Paint corrections straight onto the result with the same tools (sizes follow the patient's "
        "units); every edit can be undone. Then save the result, export one STL per bone, write a report, "
        "or use the corrected result as a new atlas.",
    ),
)

EDITOR_HTML = """<h2>The editor</h2>
<h3>Tools</h3>
<table cellpadding=3>
<tr><td><b>N</b></td><td>Navigate: drag to rotate, right-drag / wheel to zoom, middle-drag to pan.</td></tr>
<tr><td><b>F</b></td><td>Flood (the paper's paint tool): click a vertex; it and its N nearest
neighbours in breadth-first order over the mesh take the current label. Or grow by rings, or by a
geodesic radius (in the mesh's units).</td></tr>
<tr><td><b>B</b></td><td>Brush: drag over the mesh; every vertex within the brush radius (along the
surface) takes the current label. A drag that starts on the background rotates the camera.</td></tr>
<tr><td><b>E</b></td><td>Eraser: like the brush, but makes vertices unlabelled.</td></tr>
<tr><td><b>G</b></td><td>Fill: click an unlabelled patch to label all of it, up to the labelled border.</td></tr>
<tr><td><b>I</b></td><td>Eyedropper: click a vertex to make its label the current one.</td></tr>
<tr><td><b>K</b></td><td>Landmark: click the atlas surface to place a landmark; drag a visible one
to move it along the surface (one behind the bone is drawn faded, without its name, and is not
grabbed); rename (double-click its label) or delete it in the <i>Landmarks</i> panel. The
<i>Landmarks</i> toolbar button shows or hides them all. Landmark edits are atlas edits: Ctrl+Z /
Ctrl+Shift+Z undo and redo them with any tool, they mark the atlas unsaved, and saving the atlas
(or <i>Save</i> in the panel) writes <tt>&lt;atlas stem&gt;.mrk.json</tt> beside it (3D Slicer
markups), read again when the atlas is opened and carried onto every patient by a run; the result
shows them with their labels, and <i>Load truth…</i> adds the error vectors and a per-landmark error table.</td></tr>
</table>
<p>With the click tools (flood, fill, eyedropper) a drag always rotates the camera: only a click
(press and release without moving) paints. Painting only reaches vertices that face you and are
not hidden behind other parts (see the tool options), so thin bones do not bleed through.</p>
<h3>Stop rules</h3>
<p><i>Stop at other labels</i> keeps a flood inside unlabelled vertices and its own label;
<i>stop at creases</i> never crosses an edge whose faces bend by more than the angle; locked
labels are never painted over; hidden labels can't be painted.</p>
<h3>Keys</h3>
<table cellpadding=3>
<tr><td><b>1</b>–<b>9</b></td><td>make the 1st–9th label current</td></tr>
<tr><td><b>[</b> / <b>]</b></td><td>smaller / larger brush (and N for the flood)</td></tr>
<tr><td><b>Ctrl+Z</b> / <b>Ctrl+Shift+Z</b></td><td>undo / redo (one brush stroke is one step)</td></tr>
<tr><td><b>Ctrl+O</b>, <b>Ctrl+S</b>, <b>Ctrl+Shift+S</b></td><td>open, save, save as</td></tr>
<tr><td><b>R</b></td><td>reset the camera</td></tr>
<tr><td><b>F1</b></td><td>this page</td></tr>
</table>
<h3>Files</h3>
<p>Open STL, PLY, OBJ, VTK, VTP or OFF (also by dropping files on the window; dropped PNG/JPG
pictures become reference images). Save writes VTP or PLY with a per-vertex <tt>label</tt> array
and a Slicer colour table (<tt>.ctbl</tt>) beside it. Scans (NIfTI, NRRD, MetaImage, or a DICOM
folder; <i>File ▸ Open a CT scan…</i> or <i>Open DICOM folder…</i>) open as the patient: a threshold slider previews the
bone surface, <i>Build surface</i> makes it the patient; after a run, <i>Export ▸ Label map…</i>
writes the labels on the scan's own voxel grid (<tt>.seg.nrrd</tt> for 3D Slicer, <tt>.nii.gz</tt> or
<tt>.nrrd</tt> with a <tt>.ctbl</tt>), <i>Export ▸ DICOM Segmentation…</i> (a DICOM series) a DICOM SEG
over the series for PACS viewers, and the Labels stage can show one CT slice with the label map.
Add more atlases in the Segment panel to fuse them (labels voted per vertex, landmarks fused).
Work is autosaved every minute; after a crash
you are offered the recovered work at the next start.</p>"""


def help_dir() -> Path:
    from atlasseg.core.bundled import resource_path

    return Path(resource_path("help"))


def help_html() -> str:
    """The whole F1 page (pictures by file name: set the browser's search path to :func:`help_dir`)."""
    steps = "".join(
        f"<h3>{title}</h3><table><tr><td valign=top><img src='{name}' width=300></td>"
        f"<td valign=top style='padding-left:10px'>{text}</td></tr></table>"
        for name, title, text in STEPS
    )
    return (
        "<h2>atlasseg: atlas-based skull segmentation in five steps</h2>"
        "<p>The paper's workflow: paint an atlas once, then segment each patient with it, review and "
        "correct.</p>" + steps + "<hr>" + EDITOR_HTML
    )


# ---------------------------------------------------------------------------------- pictures
def _coverage_mesh(atlas):
    """The atlas with two bones left unpainted: labelled vertices grey, unlabelled magenta."""
    from atlasseg.core.mesh import LabelledMesh, LabelTable

    unl = np.isin(atlas.labels, [int(atlas.table.ids[0]), int(atlas.table.ids[4])])
    labels = np.where(unl, 2, 1).astype(np.int32)
    return LabelledMesh(
        atlas.points,
        atlas.faces,
        labels,
        LabelTable.from_arrays([1, 2], ["labelled", "unlabelled"], [(190, 190, 185), (255, 40, 200)]),
    )


def _binned(mesh, values, lo, hi, n=8):
    from atlasseg.app.model.review import ramp
    from atlasseg.core.mesh import LabelledMesh, LabelTable

    b = np.clip(((np.asarray(values, float) - lo) / max(hi - lo, 1e-12) * n).astype(int), 0, n - 1) + 1
    cols = [tuple(int(c) for c in rgb) for rgb in ramp("viridis", n)]
    return LabelledMesh(
        mesh.points,
        mesh.faces,
        b.astype(np.int32),
        LabelTable.from_arrays(range(1, n + 1), [f"bin {i}" for i in range(1, n + 1)], cols),
    )


def render_pictures(out: str | Path | None = None, size=(480, 380)) -> list[Path]:
    """Render the five step pictures from the bundled data into ``out`` (default: resources/help)."""
    from atlasseg.core.bundled import default_atlas, sample_patient
    from atlasseg.core.io import read_mesh
    from atlasseg.core.progress import run_to_end
    from atlasseg.core.runs.params import preset_params
    from atlasseg.core.runs.pipeline import iter_segment
    from atlasseg.core.runs.render import render_mesh

    out = Path(out) if out is not None else help_dir()
    out.mkdir(parents=True, exist_ok=True)
    atlas = read_mesh(default_atlas())
    patient = read_mesh(sample_patient())
    painted = np.isin(atlas.labels, atlas.table.ids[:8])  # halfway through painting
    paths = [
        render_mesh(
            atlas.with_labels(np.where(painted, atlas.labels, 0)),
            out / STEPS[0][0],
            size=size,
            anatomical=True,
        ),
        render_mesh(_coverage_mesh(atlas), out / STEPS[1][0], size=size, anatomical=True),
    ]
    from atlasseg.core.mesh import LabelledMesh
    from atlasseg.core.runs.render import anatomical_rotation

    result = run_to_end(iter_segment(atlas, patient, preset_params("fast")))
    mesh = result.mesh
    rot = anatomical_rotation(mesh)
    if rot is not None:  # into the atlas frame: the three result pictures share its view
        c = mesh.points.mean(axis=0)
        mesh = LabelledMesh((mesh.points - c) @ rot, mesh.faces, mesh.labels, mesh.table, mesh.point_data)
    paths.append(render_mesh(mesh, out / STEPS[2][0], size=size, anatomical=True))
    conf = mesh.point_data["confidence"]
    paths.append(render_mesh(_binned(mesh, conf, 0.0, 1.0), out / STEPS[3][0], size=size, anatomical=True))
    # a correction: the uncertain vertices repainted (shown lit) with their neighbours' label
    low = conf < 0.3
    labels = mesh.labels.copy()
    table = mesh.table
    if low.any():
        gid = int(table.next_id())
        from atlasseg.core.mesh import Label

        table = table.with_label(Label(gid, "corrected", (255, 40, 200)))
        labels[low] = gid
    paths.append(
        render_mesh(
            LabelledMesh(mesh.points, mesh.faces, labels, table),
            out / STEPS[4][0],
            size=size,
            anatomical=True,
        )
    )
    return paths


if __name__ == "__main__":
    for p in render_pictures(sys.argv[1] if len(sys.argv) > 1 else None):
        print(p)
