"""Atlas-editor timings on a ~300k-vertex mesh (targets: step and undo <= 30 ms, open <= 3 s;
with software GL, issue 13: one brush dab with its render <= 150 ms, rotation >= 10 frames/s),
then on the bundled atlas (issue 22, item 4: rotation >= 20 frames/s, a flood click sent as
real mouse events <= 120 ms with one render, a brush dab <= 80 ms), then a Segment run of the
sample patient under a 20 ms heartbeat (issue 22, item 3: longest GUI stall <= 250 ms, all
stalls <= 10 % of the run; app.segment.heartbeat).

While a stroke is in progress or the camera moves, the viewport draws a ~50k-triangle proxy
(``app.viewport``, level of detail); the rows say which render they include.

The mesh is real: BodyParts3D skull bones (one label each) concatenated until ~75k vertices,
then split once (each triangle into four) to ~300k vertices. The GUI rows drive a real
:class:`app.main_window.MainWindow` (needs a display: run under ``xvfb-run``); without one,
only the core rows are measured.

Run: ``xvfb-run -a python -m benchmarks bench_editor`` or ``python benchmarks/bench_editor.py``.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import SHARED, table

TARGET_VERTICES = 300_000


def build_mesh(target: int = TARGET_VERTICES):
    """A ~``target``-vertex labelled skull mesh (cached in the temp dir)."""
    import pyvista as pv

    from atlasseg.core.io import read_mesh, write_mesh
    from atlasseg.core.mesh import LabelledMesh, LabelTable

    cache = Path(tempfile.gettempdir()) / "atlasseg-bench" / f"editor_{target // 1000}k.vtp"
    if cache.exists():
        return cache
    parts_dir = SHARED / "bodyparts3d-skull"
    rows = [ln.split(",") for ln in (parts_dir / "parts.csv").read_text().splitlines()[1:]]
    pts, faces, labels, names, off = [], [], [], [], 0
    for i, (fname, _fma, name, _group) in enumerate((r for r in rows if r[3] == "bone"), 1):
        m = read_mesh(parts_dir / fname)
        pts.append(m.points)
        faces.append(m.faces + off)
        labels.append(np.full(m.n_points, i, np.int32))
        names.append(name)
        off += m.n_points
        if off * 4 >= target:
            break
    base = LabelledMesh(
        np.vstack(pts),
        np.vstack(faces),
        np.concatenate(labels),
        LabelTable.from_arrays(range(1, len(names) + 1), names),
    )
    poly = pv.PolyData(base.points, np.hstack([np.full((base.n_faces, 1), 3), base.faces]).ravel())
    fine = poly.subdivide(1, "linear")
    fpts = np.asarray(fine.points, dtype=np.float64)
    ffaces = fine.faces.reshape(-1, 4)[:, 1:]
    from scipy.spatial import cKDTree

    _, nn = cKDTree(base.points).query(fpts)
    mesh = LabelledMesh(fpts, ffaces, base.labels[nn], base.table)
    cache.parent.mkdir(parents=True, exist_ok=True)
    write_mesh(mesh, cache)
    return cache


def _median_ms(fn, trials: int) -> tuple[float, float]:
    times = []
    for _ in range(trials):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times), max(times)


def _core_rows(doc, trials: int, rng) -> list:
    from atlasseg.core.labels import paint

    adj, pts = doc.adjacency, doc.points
    seeds = rng.integers(doc.n_points, size=trials)
    rows = []
    for name, step in (
        ("core: flood N=1000 (BFS)", lambda seed: paint.grow_region(adj, seed, n_neighbours=1000)),
        ("core: flood 5 mm geodesic", lambda seed: paint.grow_region(adj, seed, radius=5.0, points=pts)),
        ("core: brush dab 3 mm", lambda seed: paint.brush(pts, adj, seed, 3.0)),
    ):
        # Each row draws its own seeds (one iterator per row, so the rows do not share one).
        it = iter(seeds)
        med, worst = _median_ms(lambda step=step, it=it: step(int(next(it))), trials)
        rows.append((name, f"{med:.1f}", f"{worst:.1f}", "-"))
    lab = doc.labels
    it = iter(seeds)
    med, worst = _median_ms(lambda: paint.fill_connected(adj, lab, int(next(it))), max(3, trials // 3))
    rows.append(("core: fill a whole bone", f"{med:.1f}", f"{worst:.1f}", "-"))
    t0 = time.perf_counter()
    paint.crease_mask(adj, pts, doc.faces, 60.0)
    rows.append(("core: crease mask (once per angle)", f"{(time.perf_counter() - t0) * 1000:.0f}", "-", "-"))
    return rows


def run(quick: bool = False) -> str:
    """Measure and return a markdown table of the editor timings."""
    from atlasseg.app.model.document import Document

    trials = 5 if quick else 15
    rng = np.random.default_rng(0)
    path = build_mesh()
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    rows = []
    header = ("step", "median ms", "max ms", "target")
    if not has_display:
        t0 = time.perf_counter()
        doc = Document.open(path)
        _ = doc.adjacency
        rows.append(
            (
                "open (read + adjacency, no GUI)",
                f"{(time.perf_counter() - t0) * 1000:.0f}",
                "-",
                "3000",
            )
        )
        rows += _core_rows(doc, trials, rng)
        return f"mesh: {doc.n_points} vertices, {doc.mesh.n_faces} faces (no display: GUI rows skipped)\n\n" + table(
            header, rows
        )

    import vtk  # noqa: F401
    from PySide6 import QtCore, QtWidgets

    import atlasseg.core.io  # noqa: F401 - the one-time VTK import is not part of "open"
    from atlasseg.app.main_window import MainWindow

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    tmp = Path(tempfile.mkdtemp(prefix="atlasseg-bench-"))
    settings = QtCore.QSettings(str(tmp / "s.ini"), QtCore.QSettings.Format.IniFormat)
    win = MainWindow(settings, recovery_dir=tmp / "rec", interactive=False)
    win.resize(1400, 900)
    win.show()
    for _ in range(10):
        app.processEvents()
    try:
        t0 = time.perf_counter()
        ok = win.open_file(path)
        doc = win.doc
        _ = doc.adjacency  # precomputed once per mesh
        win.viewport.render()
        t_open = (time.perf_counter() - t0) * 1000
        assert ok
        rows.append(("open mesh (read, show, adjacency, render)", f"{t_open:.0f}", "-", "3000"))
        w, h = win.viewport.widget.width(), win.viewport.widget.height()
        med, worst = _median_ms(win.viewport.render, trials)
        rows.append((f"render only ({w}x{h} px)", f"{med:.1f}", f"{worst:.1f}", "-"))

        lid = win.labels_panel.add_label("bench")
        tools = win.tools
        # visible seeds: picked through the real picker over the middle of the view
        picks = []
        for dx in range(-200, 201, 20):
            for dy in range(-150, 151, 30):
                p = win.viewport.pick(w // 2 + dx, h // 2 + dy)
                if p is not None:
                    picks.append(p)
        assert picks, "nothing under the viewport"
        t0 = time.perf_counter()
        tools.invalidate()
        tools.allowed_mask("atlas", doc)
        rows.append(
            (
                "visibility mask (front-facing + depth; once per camera move)",
                f"{(time.perf_counter() - t0) * 1000:.1f}",
                "-",
                "-",
            )
        )
        it = iter(picks * (2 * trials))

        tools.set_tool("flood")
        tools.settings.n_neighbours = 1000

        def flood():
            tools.click(next(it))

        med, worst = _median_ms(flood, trials)
        rows.append(("flood N=1000: grow + record + recolour + render", f"{med:.1f}", f"{worst:.1f}", "30"))

        def undo():
            doc.undo()

        med, worst = _median_ms(undo, trials)
        rows.append(("undo (revert diff + recolour + render)", f"{med:.1f}", f"{worst:.1f}", "30"))
        med, worst = _median_ms(lambda: doc.redo(), trials)
        rows.append(("redo", f"{med:.1f}", f"{worst:.1f}", "30"))

        tools.set_tool("brush")
        tools.settings.brush_radius_mm = 3.0
        lid2 = win.labels_panel.add_label("bench 2")
        tools.begin_drag(picks[0])
        flip = iter(range(10**6))

        def dab():  # alternate the label: every dab really repaints (and renders)
            win.labels_panel.set_current_label(lid if next(flip) % 2 else lid2)
            tools.dab(next(it))

        med, worst = _median_ms(dab, trials)
        vp = win.viewport
        proxy = next((m.proxy for m in vp._meshes.values() if m.proxy is not None), None)
        n_proxy = proxy.poly.n_cells if proxy is not None else 0
        t0 = time.perf_counter()
        tools.end_drag()  # back to the full mesh: one full render with the new colours
        t_end = (time.perf_counter() - t0) * 1000
        rows.append(
            (
                f"brush dab 3 mm: dab + record + recolour + render (stroke draws the "
                f"{n_proxy // 1000}k-triangle proxy)",
                f"{med:.1f}",
                f"{worst:.1f}",
                "150",
            )
        )
        rows.append(("  end of the stroke: full-mesh render", f"{t_end:.0f}", "-", "-"))
        # (without the proxy a dab costs the same plus a full-mesh render: "render only" above)

        # rotation: the camera turns 5 degrees per frame, as a drag does
        cam = vp.camera

        def turn():
            cam.Azimuth(5.0)
            vp.render()

        frames = 2 * trials
        vp.begin_interaction()  # a first drag: sizes the proxy to the machine (software GL)
        _median_ms(turn, 5)
        vp.end_interaction()
        vp.begin_interaction()
        c0 = time.process_time()
        med_rot, worst_rot = _median_ms(turn, frames)
        cpu_rot = (time.process_time() - c0) * 1000 / frames  # all threads (llvmpipe's too)
        n_rot_proxy = next((m.proxy.poly.n_cells for m in vp._meshes.values() if m.proxy is not None), 0)
        vp.end_interaction()
        rows.append(
            (
                f"rotation frame ({n_rot_proxy // 1000}k-triangle proxy drawn while the camera moves)",
                f"{med_rot:.1f}",
                f"{worst_rot:.1f}",
                f"{1000 / 10:.0f} (= 10 frames/s)",
            )
        )
        vp.lod_enabled = False
        med_rf, worst_rf = _median_ms(turn, max(3, trials // 3))
        vp.lod_enabled = True
        rows.append(
            (
                "  CPU time per proxy frame, all threads (load-independent)",
                f"{cpu_rot:.1f}",
                "-",
                "-",
            )
        )
        rows.append(("  same, full mesh", f"{med_rf:.1f}", f"{worst_rf:.1f}", "-"))
        rows.append(
            (
                "  rotation frames/s: proxy / full mesh",
                f"{1000 / med_rot:.1f} / {1000 / med_rf:.1f}",
                "-",
                ">= 10",
            )
        )
        tools.begin_drag(picks[0])  # a stroke now draws the proxy sized by the rotation
        c0 = time.process_time()
        med, worst = _median_ms(dab, trials)
        cpu_dab = (time.process_time() - c0) * 1000 / trials
        tools.end_drag()
        rows.append(
            (
                f"brush dab after that ({n_rot_proxy // 1000}k-triangle proxy)",
                f"{med:.1f}",
                f"{worst:.1f}",
                "150",
            )
        )
        rows.append(("  CPU time per dab, all threads (load-independent)", f"{cpu_dab:.1f}", "-", "-"))

        # where the time goes: the same steps with the (GL-bound) render switched off
        vp.render = lambda: None  # instance override, benchmark only
        try:
            tools.set_tool("flood")
            med, worst = _median_ms(flood, trials)
            rows.append(("  flood step without the render", f"{med:.1f}", f"{worst:.1f}", "-"))
            med, worst = _median_ms(undo, trials)
            rows.append(("  undo without the render", f"{med:.1f}", f"{worst:.1f}", "-"))
            tools.set_tool("brush")
            tools.begin_drag(picks[0])
            med, worst = _median_ms(dab, trials)
            tools.end_drag()
            rows.append(("  brush dab without the render", f"{med:.1f}", f"{worst:.1f}", "-"))
        finally:
            del vp.render
        # recolour in place without the render
        idx = np.flatnonzero(doc.labels == lid)[:2000]
        lut = doc.rgba_lut()
        med, worst = _median_ms(
            lambda: win.viewport.update_colors("atlas", lut[doc.labels[idx]], idx, render=False),
            trials,
        )
        rows.append(
            (
                "  of which: in-place scalar update (2000 vertices)",
                f"{med:.2f}",
                f"{worst:.2f}",
                "-",
            )
        )
        rows += _core_rows(doc, trials, rng)
        rows += _bundled_rows(app, win, trials)
        rows += _run_rows(app, win)
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        info = (
            f"mesh: {doc.n_points} vertices, {doc.mesh.n_faces} faces; GL: "
            f"{_gl_renderer(win)}; window 1400x900; {os.cpu_count()} CPUs, load average "
            f"{load:.1f} at the end (wall times grow with the load; CPU times much less)\n\n"
        )
    finally:
        win.interactive = False
        win.close()
        app.processEvents()
    return info + table(header, rows)


def _count_renders(vp):
    """A callable returning the renders of ``vp``'s window since the last call."""
    from vtkmodules.vtkCommonCore import vtkCommand

    seen = [0]
    vp.plotter.render_window.AddObserver(vtkCommand.RenderEvent, lambda *_a: seen.__setitem__(0, seen[0] + 1))

    def take() -> int:
        n, seen[0] = seen[0], 0
        return n

    return take


def _bundled_rows(app, win, trials: int) -> list:
    """The bundled atlas in the editor: rotation, a flood click by real events, a brush dab."""
    from PySide6 import QtCore, QtGui, QtWidgets

    from atlasseg.app.viewport import LOD_FRAME_MS
    from atlasseg.core.bundled import default_atlas

    win.interactive = False
    assert win.open_file(default_atlas())
    vp, tools = win.viewport, win.tools
    vp.view_preset("left")
    app.processEvents()
    vp.render()
    vp.render()  # the second is a plain frame: its time decides the level of detail
    rows = [
        (
            f"bundled atlas: full frame (decides the level of detail: proxy above {LOD_FRAME_MS:.0f} ms)",
            f"{vp.frame_ms:.1f}",
            "-",
            "-",
        )
    ]
    cam = vp.camera

    def turn():
        cam.Azimuth(5.0)
        vp.render()

    vp.begin_interaction()
    _median_ms(turn, 5)  # the first drag sizes the proxy
    vp.end_interaction()
    vp.begin_interaction()
    med, worst = _median_ms(turn, 2 * trials)
    proxy = next((m.proxy.poly.n_cells for m in vp._meshes.values() if m.proxy is not None), 0)
    vp.end_interaction()
    rows.append(
        (
            f"bundled atlas: rotation frame ({f'{proxy // 1000}k-triangle proxy' if proxy else 'full mesh'})",
            f"{med:.1f} ({1000 / med:.0f} frames/s)",
            f"{worst:.1f}",
            "50 (= 20 frames/s)",
        )
    )
    vp.view_preset("left")
    tools.invalidate()
    w, h = vp.widget.width(), vp.widget.height()
    spots = [QtCore.QPointF(w / 2 + dx, h / 2 + dy) for dx in range(-120, 121, 40) for dy in range(-80, 81, 40)]
    spots = [p for p in spots if vp.pick(p.x(), p.y()) is not None]
    lid = win.labels_panel.add_label("bench")
    win.labels_panel.set_current_label(lid)
    tools.set_tool("flood")
    tools.settings.n_neighbours = 1000
    take = _count_renders(vp)
    it = iter(spots * 4)
    renders = []

    def click():
        pos = next(it)
        for kind in (QtCore.QEvent.Type.MouseButtonPress, QtCore.QEvent.Type.MouseButtonRelease):
            held = (
                QtCore.Qt.MouseButton.LeftButton
                if kind == QtCore.QEvent.Type.MouseButtonPress
                else QtCore.Qt.MouseButton.NoButton
            )
            ev = QtGui.QMouseEvent(
                kind,
                pos,
                vp.widget.mapToGlobal(pos),
                QtCore.Qt.MouseButton.LeftButton,
                held,
                QtCore.Qt.KeyboardModifier.NoModifier,
            )
            QtWidgets.QApplication.sendEvent(vp.widget, ev)

    take()
    times = []
    for _ in range(min(trials, len(spots))):
        t0 = time.perf_counter()
        click()
        times.append((time.perf_counter() - t0) * 1000)
        app.processEvents()
        renders.append(take())
    rows.append(
        (
            "bundled atlas: flood click N=1000 by real events (grow, record, recolour, render)",
            f"{statistics.median(times):.1f}",
            f"{max(times):.1f}",
            "120",
        )
    )
    rows.append(("  renders per click", f"{statistics.median(renders):.0f}", f"{max(renders)}", "1"))
    tools.set_tool("brush")
    tools.settings.brush_radius_mm = 3.0
    lid2 = win.labels_panel.add_label("bench 2")
    tools.begin_drag(vp.pick(spots[0].x(), spots[0].y()))
    flip = iter(range(10**6))
    it2 = iter(spots * 4)

    def dab():  # one coalesced mouse move of a stroke: picks, dabs, ring, one render
        win.labels_panel.set_current_label(lid if next(flip) % 2 else lid2)
        p = next(it2)
        tools._pending_move = (p.x(), p.y(), True)
        tools._flush_move()

    take()
    med, worst = _median_ms(dab, min(trials, len(spots)))
    n_dab = take()
    tools.end_drag()
    rows.append(
        (
            "bundled atlas: brush dab 3 mm (pick, paint, recolour, ring, render)",
            f"{med:.1f}",
            f"{worst:.1f}",
            "80",
        )
    )
    rows.append(("  renders per dab", f"{n_dab / max(1, min(trials, len(spots))):.0f}", "-", "1"))
    return rows


def _run_rows(app, win) -> list:
    """A Segment run of the sample patient ("fast" preset) under the 20 ms heartbeat."""
    from PySide6 import QtCore

    from atlasseg.app.segment import install
    from atlasseg.app.segment.heartbeat import Heartbeat
    from atlasseg.core.runs.params import preset_params

    wf = install(win)
    win.segment_sample()
    wf.run_panel.params_panel.set_params(preset_params("fast"))
    for _ in range(20):
        app.processEvents()
    ctl = wf.controller
    loop = QtCore.QEventLoop()

    def shown():  # measured until the result is shown in Review (wf.finishing), and 200 ms more
        if wf.finishing:
            QtCore.QTimer.singleShot(10, shown)
        else:
            QtCore.QTimer.singleShot(200, loop.quit)

    ctl.run_finished.connect(shown)
    ctl.run_failed.connect(lambda _m: loop.quit())
    beat = Heartbeat()
    beat.start()
    wf.run_panel.run_button.click()
    loop.exec()
    st = beat.stop()
    return [
        (
            "Segment run of the sample (fast): click to the result in Review, wall",
            f"{1000 * st.duration_s:.0f}",
            "-",
            "-",
        ),
        ("  longest GUI stall (wall)", f"{st.longest_ms:.0f}", "-", "250"),
        ("  all stalls, share of the run (wall)", f"{st.share:.0%}", "-", "10%"),
        (
            "  GUI thread's own CPU: longest / share of the run",
            f"{st.longest_busy_ms:.0f} / {st.busy_share:.0%}",
            "-",
            "250 / 10%",
        ),
    ]


def _gl_renderer(win) -> str:
    try:
        caps = win.viewport.plotter.render_window.ReportCapabilities()
        line = next(ln for ln in caps.splitlines() if "renderer string" in ln)
        return line.split(":", 1)[1].strip()
    except (StopIteration, AttributeError):
        return "unknown"


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv))
