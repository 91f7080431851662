"""Scans: the whole CT-in, label-map-out run (read, bone surface, segment, label map) on the
synthetic head CT, and the bone surfaces of the mouse micro-CT scans.

Each CT run is a separate process reading a ``.nii.gz`` with default parameters; its peak
memory is that process's VmHWM, ``total s`` its wall time from start (imports included) and
``CPU s`` its user + system time (on a shared machine, wall time depends on the load). The
label map's bone-voxel accuracy is scored against the synthetic CT's voxel ground truth
(voxels bone in both; ``overlap`` is the Dice of the two bone masks). Targets (issue "CT in,
label map out"): 300x300x250 at 1 mm, accuracy >= 0.95, <= 15 s, <= 2 GB; 512x512x400,
<= 40 s, <= 3 GB, on 2 cores.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import ROOT, SHARED, table

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from atlasseg.core.bundled import default_atlas
from atlasseg.core.io import read_mesh, write_mesh
from atlasseg.core.volumes.reading import read_volume, write_labelmap
from atlasseg.core.volumes.labelmap import labelmap_from_surface
from atlasseg.core.runs.pipeline import segment
from atlasseg.core.volumes.surface import bone_surface
t = {}
atlas = read_mesh(default_atlas(), require_labels=True)
s = time.perf_counter(); vol = read_volume(sys.argv[1]); t["read"] = time.perf_counter() - s
s = time.perf_counter(); surf = bone_surface(vol); t["surface"] = time.perf_counter() - s
s = time.perf_counter(); res = segment(atlas, surf.mesh); t["segment"] = time.perf_counter() - s
s = time.perf_counter(); lm = labelmap_from_surface(vol, surf.mask, res.mesh); t["labelmap"] = time.perf_counter() - s
s = time.perf_counter()
write_mesh(res.mesh, sys.argv[2] + ".vtp", color_table=True)
write_labelmap(lm, res.mesh.table, sys.argv[2] + ".seg.nrrd")
t["write"] = time.perf_counter() - s
t["total"] = time.perf_counter() - t0
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")) / 1024
import resource
ru = resource.getrusage(resource.RUSAGE_SELF)
t["cpu"] = ru.ru_utime + ru.ru_stime
print(json.dumps({"t": t, "rss_mb": hwm, "points": surf.mesh.n_points, "bone": int(surf.mask.sum())}))
"""


def _ct_row(label, ct, tmp: Path) -> list:
    import numpy as np
    import SimpleITK as sitk
    import slicerio

    from atlasseg.core.volumes.labelmap import labelmap_accuracy

    path = tmp / f"{label}.nii.gz"
    sitk.WriteImage(ct.volume.to_sitk(), str(path))
    out = subprocess.run([sys.executable, "-c", CHILD, str(path), str(tmp / f"{label}_out")],
                         capture_output=True, text=True, cwd=ROOT, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    seg = slicerio.read_segmentation(str(tmp / f"{label}_out.seg.nrrd"))
    score = labelmap_accuracy(np.asarray(seg["voxels"]).transpose(2, 1, 0), ct.truth.array)
    t = r["t"]
    ni, nj, nk = ct.volume.size
    return [f"{ni}x{nj}x{nk} @ {ct.volume.spacing[0]:g} mm", f"{r['bone']:,}", f"{r['points']:,}",
            f"{score['accuracy']:.4f}", f"{score['overlap']:.3f}", f"{t['read']:.1f}", f"{t['surface']:.1f}",
            f"{t['segment']:.1f}", f"{t['labelmap']:.1f}", f"{t['write']:.1f}", f"{t['total']:.1f}", f"{t['cpu']:.1f}",
            f"{r['rss_mb']:.0f}"]


def _mouse_rows() -> list:
    from atlasseg.core.graph import components
    from atlasseg.core.volumes.reading import read_volume
    from atlasseg.core.volumes.surface import bone_surface, suggest_threshold

    rows = []
    for path in sorted((SHARED / "mouse-ct").glob("*.nii.gz")):
        vol = read_volume(path)
        auto, _ = suggest_threshold(vol)
        cells = [path.name.split(".")[0], " x ".join(map(str, vol.size))]
        for thr in (auto, 40.0):
            s = time.perf_counter()
            raw = bone_surface(vol, threshold=thr, target_points=0)
            sec = time.perf_counter() - s
            n_comp, comp = components(raw.mesh.faces, raw.mesh.n_points)
            big = sorted(__import__("numpy").bincount(comp).tolist(), reverse=True)[:3]
            cells += [f"{thr:g}", f"{raw.mesh.n_points:,}", f"{raw.components[0]}/{raw.components[1]}",
                      "/".join(f"{b // 1000}k" for b in big), f"{sec:.1f}"]
        rows.append(cells)
    return rows


def run(quick: bool = False) -> str:
    from tests.synthetic_ct import make_synthetic_ct

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = [("ct2mm", dict(spacing=2.0))] if quick else [
            ("ct1mm", dict(spacing=1.0)),  # 300 x 300 x 250
            ("ct512", dict(spacing=0.6, size=(512, 512, 400))),
        ]
        for label, kw in cases:
            ct = make_synthetic_ct(seed=7, **kw)
            rows.append(_ct_row(label, ct, tmp))
            del ct
    out = table(["synthetic CT", "bone voxels", "surface vertices", "accuracy", "overlap", "read s",
                 "surface s", "segment s", "label map s", "write s", "total s", "CPU s", "peak MB"], rows)
    if (SHARED / "mouse-ct").exists() and not quick:
        out += "\n\nMouse micro-CT (uint8), flying edges before decimation: auto (Otsu) and 40\n\n"
        out += table(["strain", "size", "auto thr", "vertices", "voxel comps kept", "largest surface comps",
                      "s", "thr", "vertices", "voxel comps kept", "largest surface comps", "s"],
                     _mouse_rows())
    return out


def picture(path: str) -> dict:
    """docs/ct_labelmap.png: three slices of the 1 mm synthetic CT with the label map of
    ``atlasseg segment default ct.nii.gz --labelmap ct.seg.nrrd`` over them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import SimpleITK as sitk
    import slicerio

    from atlasseg.core.volumes.labelmap import labelmap_accuracy
    from tests.synthetic_ct import make_synthetic_ct

    ct = make_synthetic_ct(spacing=1.0, seed=7)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sitk.WriteImage(ct.volume.to_sitk(), str(tmp / "ct.nii.gz"))
        subprocess.run([sys.executable, "-m", "atlasseg", "segment", "default", str(tmp / "ct.nii.gz"),
                        "-o", str(tmp / "ct.vtp"), "--labelmap", str(tmp / "ct.seg.nrrd"), "-q"],
                       check=True, cwd=ROOT)
        seg = slicerio.read_segmentation(str(tmp / "ct.seg.nrrd"))
    lab = np.asarray(seg["voxels"]).transpose(2, 1, 0)
    score = labelmap_accuracy(lab, ct.truth.array)
    lut = np.zeros((256, 3))
    for s in seg["segments"]:
        lut[s["labelValue"]] = s["color"]
    ni, nj, nk = ct.volume.size
    views = [("axial slice k=%d", lambda a, n: a[n], nk // 2 + 10),
             ("coronal slice j=%d", lambda a, n: a[:, n, :], nj // 2),
             ("sagittal slice i=%d", lambda a, n: a[:, :, n], ni // 2 + 25)]
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.6))
    for ax, (title, take, n) in zip(axes, views):
        grey = np.clip((take(ct.volume.array, n).astype(float) + 200) / 1600, 0, 1)
        rgb = np.repeat(grey[..., None], 3, axis=2)
        lab2 = take(lab, n)
        m = lab2 > 0
        rgb[m] = 0.45 * rgb[m] + 0.55 * lut[lab2[m]]
        ax.imshow(rgb, origin="lower", interpolation="nearest")
        ax.set_title(title % n + " (scan grid, oblique)")
        ax.axis("off")
    fig.suptitle(f"synthetic CT {ni}x{nj}x{nk} @ 1 mm, label map from `atlasseg segment default ct.nii.gz "
                 f"--labelmap ct.seg.nrrd`: bone-voxel accuracy {score['accuracy']:.3f}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return score


def thick_slice_ct(slice_mm: float = 5.0, pixel_mm: float = 0.8, seed: int = 3):
    """(volume, skull): the synthetic head CT scanned with thick slices, each the average of
    the 1 mm slices it covers (the partial volume of a real thick slice), noise added after;
    ``skull`` is the true surface (LPS mm)."""
    import numpy as np

    from atlasseg.core.volumes.volume import Volume
    from tests.synthetic_ct import make_synthetic_ct

    n = int(round(slice_mm))
    fine = make_synthetic_ct(spacing=(pixel_mm, pixel_mm, slice_mm / n), seed=seed, noise=0.0)
    arr = fine.volume.array.astype(np.float32)
    nk = arr.shape[0] // n
    thick = arr[: nk * n].reshape(nk, n, *arr.shape[1:]).mean(axis=1)
    thick += np.random.default_rng(seed).normal(0.0, 20.0, thick.shape).astype(np.float32)
    v = fine.volume
    origin = v.world(np.array([[0.0, 0.0, (n - 1) / 2]]))[0]
    vol = Volume(np.round(thick).astype(np.int16), np.array([pixel_mm, pixel_mm, slice_mm]), origin,
                  v.direction, units="HU", source=f"synthetic CT, {slice_mm:g} mm slices", modality="CT")
    return vol, fine.skull


def terracing(mesh, skull, slice_axis) -> dict:
    """How far ``mesh`` is from the true surface ``skull``: distances (mm) of its vertices to
    it, and the angle (degrees) between each vertex normal and the nearest true vertex's,
    over all vertices and on sloped bone (true normal 15-60 degrees from the slice axis, where
    terraces show)."""
    import numpy as np
    from scipy.spatial import cKDTree

    sk = skull.to_pyvista().compute_normals(point_normals=True, cell_normals=False, auto_orient_normals=True)
    pv = mesh.to_pyvista().compute_normals(point_normals=True, cell_normals=False, auto_orient_normals=True)
    dist = np.abs(np.asarray(pv.compute_implicit_distance(sk)["implicit_distance"]))
    _, nn = cKDTree(sk.points).query(pv.points)
    true_n = np.asarray(sk.point_data["Normals"])[nn]
    cos = np.abs((np.asarray(pv.point_data["Normals"]) * true_n).sum(axis=1))
    ang = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    slope = np.degrees(np.arccos(np.clip(np.abs(true_n @ slice_axis), 0.0, 1.0)))
    sloped = (slope > 15) & (slope < 60) & (dist < 2.0)
    return {"distance median": float(np.median(dist)), "distance p90": float(np.percentile(dist, 90)),
            "normal median": float(np.median(ang)), "sloped normal median": float(np.median(ang[sloped]))}


def thick_picture(path: str) -> dict:
    """docs/thick_slices.png: the bone surface of a 0.8 mm x 5 mm-slice synthetic head CT
    before (flying edges only) and after the thick-slice default, beside the true skull."""
    import pyvista as pv

    from atlasseg.core.volumes.surface import SurfaceParams, bone_surface

    vol, skull = thick_slice_ct()
    axis = vol.direction[:, 2]
    p = SurfaceParams()
    runs = {}
    for name, kw in (("before", dict(thick_slice_iterations=0)), ("after", {})):
        s = time.perf_counter()
        mesh = bone_surface(vol, **kw).mesh
        runs[name] = (mesh, terracing(mesh, skull, axis), time.perf_counter() - s)
    ratio = vol.spacing[2] / vol.spacing[0]
    titles = {"before": "before: flying edges only",
              "after": (f"after (default): {p.thick_slice_iterations} windowed-sinc iterations\n"
                        f"at passband (0.8 / 5)^2 = {(vol.spacing[0] / vol.spacing[2]) ** 2:.3g}")}
    pl = pv.Plotter(shape=(1, 3), window_size=(1800, 640), off_screen=True, border=False)
    for col, name in enumerate(("before", "after", "truth")):
        pl.subplot(0, col)
        mesh = skull if name == "truth" else runs[name][0]
        pl.add_mesh(mesh.to_pyvista().compute_normals(auto_orient_normals=True), color="ivory",
                    smooth_shading=True, specular=0.3)
        if name == "truth":
            text = "true skull surface"
        else:
            m = runs[name][1]
            text = (f"{titles[name]}\nnormals off the truth on sloped bone: {m['sloped normal median']:.1f} deg"
                    f"\ndistance to the truth: median {m['distance median']:.2f}, 90% {m['distance p90']:.2f} mm")
        pl.add_text(text, font_size=10, position="upper_left")
        pl.set_background("white")
        pl.view_vector((1.0, -0.35, 0.25), viewup=(0, 0, 1))
        pl.camera.zoom(1.35)
    pl.link_views()
    pl.screenshot(path)
    pl.close()
    ni, nj, nk = vol.size
    out = {name: dict(r[1], seconds=round(r[2], 1)) for name, r in runs.items()}
    out["scan"] = f"{ni}x{nj}x{nk} at 0.8 x 0.8 x 5 mm ({ratio:.2f} x)"
    return out


if __name__ == "__main__":
    if "--thick-picture" in sys.argv:
        print(thick_picture(sys.argv[sys.argv.index("--thick-picture") + 1]))
    elif "--picture" in sys.argv:
        print(picture(sys.argv[sys.argv.index("--picture") + 1]))
    else:
        print(run(quick="--quick" in sys.argv))
