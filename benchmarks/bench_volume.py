"""Scans: the whole CT-in, label-map-out run (read, bone surface, segment, label map) on the
synthetic head CT, and the bone surfaces of the mouse micro-CT scans.

Each CT run is a separate process reading a ``.nii.gz`` with default parameters; its peak
memory is that process's VmHWM, ``total s`` its wall time from start (imports included) and
``CPU s`` its user + system time (on a shared machine, wall time depends on the load). The
label map's bone-voxel accuracy is scored against the synthetic CT's voxel ground truth
(voxels bone in both; ``overlap`` is the Dice of the two bone masks). Targets (issue "CT in,
label map out"): 300x300x250 at 1 mm, accuracy >= 0.95, <= 15 s, <= 2 GB; 512x512x400,
<= 40 s, <= 3 GB, on 2 cores.

The DICOM table (``--dicom`` alone): a head CT written as a DICOM series with an 18 degree
gantry tilt and slices 1 mm, then 1.5 mm apart (table steps), beside the same anatomy written
as a regular series of the grid the tilted one is read onto (target: at most 1.3x its time);
the scan with a head holder's bars, a curved table and C1-C3 (``add_clutter``), whose
``non-skull labelled 0`` is the share of the clutter's surface vertices labelled 0 ("other")
and ``skull labelled 0`` that of the true skull's; and a 512 x 512 x 300 DICOM series, DICOM
to label map (target <= 15 s, <= 2 GB on 2 cores). ``DICOM SEG`` is the time of writing the
label map as a DICOM Segmentation too, and the peak memory after it (not in the total, the CPU
time or the peak of the row). ``load`` is the 1-minute load average at the row's end: on a
shared machine the wall time grows with it, the CPU time much less; with nothing else running
the wall time is about the CPU time or less (flying edges, the KD-tree queries and the
thin-plate splines use both cores). ``--thick-picture PNG`` draws ``docs/thick_slices.png`` and
prints its figures.

Last ``--dicom`` run (2 cores shared with other work, load average 3.4 to 4.1):

=============================== =============== ======= ===== ==== ======= ======== =========== =========
scan                            grid read       total s CPU s load peak MB accuracy non-skull 0 skull 0
=============================== =============== ======= ===== ==== ======= ======== =========== =========
regular grid (DICOM)            300 x 318 x 251 11.0    9.1   4.0  788     0.9770   -           0.00 %
tilted 18 deg, 1/1.5 mm (DICOM) 300 x 318 x 251 9.9     8.3   4.1  795     0.9752   -           0.00 %
holder + table + C1-C3          300 x 300 x 250 14.2    14.0  3.4  855     0.9755   100.0 %     0.00 %
512 x 512 x 300 (DICOM)         512 x 512 x 300 14.3    12.9  3.7  957     0.9759   -           0.00 %
=============================== =============== ======= ===== ==== ======= ======== =========== =========

The tilted row takes 0.90x the regular one's time (CPU 0.91x). The 512 x 512 x 300 run took
17.1 CPU s and 1289 MB before the bone surface, the label map and its file worked inside the
bone's bounding box (and the label map by blocks), 12.9 to 14.0 CPU s and 957 MB after (CPU s
per stage, before -> after, over runs under load: read 1.1-1.3, surface 6.8 -> 3.8-4.8,
segment 3.9-4.2 (not changed), label map 3.4 -> 2.0-2.2, label map file 0.9 -> 0.6). Its DICOM
SEG takes 5.0 s more and peaks at 1116 MB.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # python benchmarks/bench_volume.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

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
import resource
ru = resource.getrusage(resource.RUSAGE_SELF)
t["cpu"] = ru.ru_utime + ru.ru_stime  # scan to label map, as the total (not the DICOM SEG below)
def peak():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")) / 1024
hwm = peak()
if vol.dicom_files:  # DICOM out too (not in the total: scan to label map)
    from atlasseg.core.volumes.dicom_seg import write_dicom_seg
    s = time.perf_counter(); write_dicom_seg(lm, res.mesh.table, sys.argv[2] + ".seg.dcm")
    t["dicom_seg"] = time.perf_counter() - s
    t["dicom_seg_mb"] = peak()
t["load"] = float(open("/proc/loadavg").read().split()[0])  # 1-minute load average at the end
print(json.dumps({"t": t, "rss_mb": hwm, "points": surf.mesh.n_points, "bone": int(surf.mask.sum()),
                  "size": list(vol.size)}))
"""


def _ct_row(label, ct, tmp: Path) -> list:
    import numpy as np
    import SimpleITK as sitk
    import slicerio

    from atlasseg.core.volumes.labelmap import labelmap_accuracy

    path = tmp / f"{label}.nii.gz"
    sitk.WriteImage(ct.volume.to_sitk(), str(path))
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(path), str(tmp / f"{label}_out")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    r = json.loads(out.stdout.strip().splitlines()[-1])
    seg = slicerio.read_segmentation(str(tmp / f"{label}_out.seg.nrrd"))
    score = labelmap_accuracy(np.asarray(seg["voxels"]).transpose(2, 1, 0), ct.truth.array)
    t = r["t"]
    ni, nj, nk = ct.volume.size
    return [
        f"{ni}x{nj}x{nk} @ {ct.volume.spacing[0]:g} mm",
        f"{r['bone']:,}",
        f"{r['points']:,}",
        f"{score['accuracy']:.4f}",
        f"{score['overlap']:.3f}",
        f"{t['read']:.1f}",
        f"{t['surface']:.1f}",
        f"{t['segment']:.1f}",
        f"{t['labelmap']:.1f}",
        f"{t['write']:.1f}",
        f"{t['total']:.1f}",
        f"{t['cpu']:.1f}",
        f"{r['rss_mb']:.0f}",
    ]


# ---------------------------------------------------------------------------------------
# DICOM in: a tilted, variably spaced series, the same anatomy on a regular grid, clutter
# ---------------------------------------------------------------------------------------
TILT_DEG = 18.0
#: table steps (mm) of the tilted series: 1 mm over the face, then 1.5 mm over the vault
TILT_STEPS = [1.0] * 130 + [1.5] * 80


def tilted_series(
    ct, folder: Path, *, tilt: float = TILT_DEG, steps=TILT_STEPS, rows: int = 240, cols: int = 300
) -> list[Path]:
    """Write ``ct``'s scan as an axial DICOM series with a gantry tilt and variable slice
    distances: slice ``n`` is the plane through (centre x, centre y, z_n) with rows along
    (0, cos t, sin t), sampled trilinearly from the scan (1 mm pixels), z stepping by
    ``steps``."""
    import numpy as np
    from scipy import ndimage

    from tests.core.volumes.dicom_writer import slice_points, write_slice

    vol = ct.volume
    t = np.radians(tilt)
    iop = np.array([1.0, 0.0, 0.0, 0.0, np.cos(t), np.sin(t)])
    row, col = iop[:3], iop[3:]
    z = np.concatenate([[0.0], np.cumsum(steps)])
    z += ct.centre[2] - z[-1] / 2
    arr = vol.array.astype(np.float32)
    files = []
    for n, zn in enumerate(z):
        corner = np.array([ct.centre[0], ct.centre[1], zn]) - (cols - 1) / 2 * row - (rows - 1) / 2 * col
        ijk = vol.index(slice_points(corner, iop, rows, cols))
        hu = ndimage.map_coordinates(arr, [ijk[:, 2], ijk[:, 1], ijk[:, 0]], order=1, mode="constant", cval=-1000.0)
        files.append(
            write_slice(
                folder / f"IM{n:04d}.dcm",
                np.rint(hu).astype(np.int16).reshape(rows, cols),
                position=corner,
                iop=iop,
                series_uid="1.2.826.0.1.3680043.9.7.21",
                number=n + 1,
                tilt_deg=tilt,
                description="tilted head CT",
            )
        )
    return files


def truth_on(ct, shape, ijk_to_lps):
    """(nk, nj, ni) the synthetic CT's true labels sampled (nearest voxel) on another grid."""
    import numpy as np

    nk, nj, ni = shape
    out = np.zeros(shape, dtype=np.uint8)
    jj, ii = np.meshgrid(np.arange(nj), np.arange(ni), indexing="ij")
    plane = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.float64)
    truth = ct.truth
    size = np.array(truth.size)
    for k in range(nk):
        lps = plane @ ijk_to_lps[:3, :2].T + k * ijk_to_lps[:3, 2] + ijk_to_lps[:3, 3]
        idx = np.rint(truth.index(lps)).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < size), axis=1)
        vals = np.zeros(len(idx), dtype=np.uint8)
        vals[ok] = truth.array[idx[ok, 2], idx[ok, 1], idx[ok, 0]]
        out[k] = vals.reshape(nj, ni)
    return out


def zero_shares(ct, mesh_path: Path) -> tuple[float, float]:
    """(share of the non-skull (clutter) surface labelled 0, share of the skull surface
    labelled 0) of the segmented surface: a vertex is clutter when its voxel is within 1 voxel
    of ``ct.clutter`` and 2 of no bone, skull when within 1 voxel of the true bone."""
    import numpy as np
    from scipy import ndimage

    from atlasseg.core.io import read_mesh

    mesh = read_mesh(mesh_path)
    vol = ct.volume
    idx = np.clip(np.rint(vol.index(mesh.points)).astype(np.int64), 0, np.array(vol.size) - 1)
    at = (idx[:, 2], idx[:, 1], idx[:, 0])
    bone = ct.truth.array > 0
    skull = ndimage.binary_dilation(bone, iterations=1)[at]
    zero = mesh.labels == 0
    if ct.clutter is None:
        return float("nan"), float(zero[skull].mean())
    near_bone = ndimage.binary_dilation(bone, iterations=2)[at]
    clutter = ndimage.binary_dilation(ct.clutter, iterations=1)[at] & ~near_bone
    other = float(zero[clutter].mean()) if clutter.any() else float("nan")
    return other, float(zero[skull & ~clutter].mean())


def _dicom_row(label, ct, scan: Path, tmp: Path) -> list:
    """One row of the DICOM table: the child's run of ``scan`` (a folder or a file)."""
    import numpy as np
    import slicerio

    from atlasseg.core.volumes.labelmap import labelmap_accuracy

    stem = tmp / (Path(scan).name.split(".")[0] + "_out")
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(scan), str(stem)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if out.returncode:
        raise RuntimeError(f"{label}: {out.stderr.strip().splitlines()[-1:]}")
    r = json.loads(out.stdout.strip().splitlines()[-1])
    seg = slicerio.read_segmentation(str(stem) + ".seg.nrrd")
    pred = np.asarray(seg["voxels"]).transpose(2, 1, 0)
    m = np.asarray(seg["ijkToLPS"], dtype=np.float64)
    truth = (
        ct.truth.array
        if pred.shape == ct.truth.array.shape and np.allclose(m, ct.truth.ijk_to_lps, atol=1e-4)
        else truth_on(ct, pred.shape, m)
    )
    score = labelmap_accuracy(pred, truth)
    other, skull0 = zero_shares(ct, Path(str(stem) + ".vtp"))
    t = r["t"]
    return [
        label,
        " x ".join(map(str, r["size"])),
        f"{t['read']:.1f}",
        f"{t['surface']:.1f}",
        f"{t['segment']:.1f}",
        f"{t['labelmap']:.1f}",
        f"{t['total']:.1f}",
        f"{t['cpu']:.1f}",
        f"{t['load']:.1f}",
        f"{r['rss_mb']:.0f}",
        f"{score['accuracy']:.4f}",
        f"{score['overlap']:.3f}",
        "-" if np.isnan(other) else f"{other:.1%}",
        f"{skull0:.2%}",
        f"{t['dicom_seg']:.1f} s, {t['dicom_seg_mb']:.0f} MB" if "dicom_seg" in t else "-",
    ]


DICOM_HEADERS = [
    "scan",
    "grid read",
    "read s",
    "surface s",
    "segment s",
    "label map s",
    "total s",
    "CPU s",
    "load",
    "peak MB",
    "accuracy",
    "overlap",
    "non-skull labelled 0",
    "skull labelled 0",
    "DICOM SEG (time, peak)",
]


def dicom_rows(tmp: Path, quick: bool = False) -> list:
    """The tilted, variably spaced series and the same anatomy as a regular DICOM series of
    the grid it is read onto; the scan with a head holder, a table and C1-C3 (a NIfTI file);
    a 512 x 512 x 300 DICOM series."""
    import SimpleITK as sitk

    from atlasseg.core.volumes.dicom import list_dicom_series
    from tests.synthetic_ct import add_clutter, make_synthetic_ct, write_dicom_series

    rows = []
    ct = make_synthetic_ct(spacing=1.0, seed=7, direction_angles=(0.0, 0.0, 0.0))
    tilted_series(ct, tmp / "tilted")
    grid = list_dicom_series(tmp / "tilted")[0].geometry
    regular = make_synthetic_ct(spacing=1.0, size=grid.grid_size, seed=7, direction_angles=(0.0, 0.0, 0.0))
    write_dicom_series(regular.volume, tmp / "regular")
    rows.append(_dicom_row("regular grid (DICOM)", regular, tmp / "regular", tmp))
    del regular
    rows.append(_dicom_row(f"tilted {TILT_DEG:g} deg, 1/1.5 mm (DICOM)", ct, tmp / "tilted", tmp))
    busy = add_clutter(ct, ("holder", "table", "vertebrae"))
    del ct
    sitk.WriteImage(busy.volume.to_sitk(), str(tmp / "clutter.nii.gz"))
    rows.append(_dicom_row("holder + table + C1-C3", busy, tmp / "clutter.nii.gz", tmp))
    del busy
    if not quick:
        big = make_synthetic_ct(spacing=0.6, size=(512, 512, 300), seed=7)
        write_dicom_series(big.volume, tmp / "big")
        rows.append(_dicom_row("512 x 512 x 300 (DICOM)", big, tmp / "big", tmp))
    return rows


def dicom_table(big: bool = True) -> str:
    """The DICOM rows (:func:`dicom_rows`) as a table, with the load average before them."""
    load = " ".join(open("/proc/loadavg").read().split()[:3])
    with tempfile.TemporaryDirectory() as tmp:
        rows = dicom_rows(Path(tmp), quick=not big)
    return (
        f"DICOM in: a tilted, variably spaced series vs the same anatomy on the regular grid it is "
        f"read onto, and clutter (load average before: {load})\n\n" + table(DICOM_HEADERS, rows)
    )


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
            _, comp = components(raw.mesh.faces, raw.mesh.n_points)
            big = sorted(__import__("numpy").bincount(comp).tolist(), reverse=True)[:3]
            cells += [
                f"{thr:g}",
                f"{raw.mesh.n_points:,}",
                f"{raw.components[0]}/{raw.components[1]}",
                "/".join(f"{b // 1000}k" for b in big),
                f"{sec:.1f}",
            ]
        rows.append(cells)
    return rows


def run(quick: bool = False) -> str:
    from tests.synthetic_ct import make_synthetic_ct

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = (
            [("ct2mm", dict(spacing=2.0))]
            if quick
            else [
                ("ct1mm", dict(spacing=1.0)),  # 300 x 300 x 250
                ("ct512", dict(spacing=0.6, size=(512, 512, 400))),
            ]
        )
        for label, kw in cases:
            ct = make_synthetic_ct(seed=7, **kw)
            rows.append(_ct_row(label, ct, tmp))
            del ct
    out = table(
        [
            "synthetic CT",
            "bone voxels",
            "surface vertices",
            "accuracy",
            "overlap",
            "read s",
            "surface s",
            "segment s",
            "label map s",
            "write s",
            "total s",
            "CPU s",
            "peak MB",
        ],
        rows,
    )
    if not quick:
        out += "\n\n" + dicom_table()
    if (SHARED / "mouse-ct").exists() and not quick:
        out += "\n\nMouse micro-CT (uint8), flying edges before decimation: auto (Otsu) and 40\n\n"
        out += table(
            [
                "strain",
                "size",
                "auto thr",
                "vertices",
                "voxel comps kept",
                "largest surface comps",
                "s",
                "thr",
                "vertices",
                "voxel comps kept",
                "largest surface comps",
                "s",
            ],
            _mouse_rows(),
        )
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
        subprocess.run(
            [
                sys.executable,
                "-m",
                "atlasseg",
                "segment",
                "default",
                str(tmp / "ct.nii.gz"),
                "-o",
                str(tmp / "ct.vtp"),
                "--labelmap",
                str(tmp / "ct.seg.nrrd"),
                "-q",
            ],
            check=True,
            cwd=ROOT,
        )
        seg = slicerio.read_segmentation(str(tmp / "ct.seg.nrrd"))
    lab = np.asarray(seg["voxels"]).transpose(2, 1, 0)
    score = labelmap_accuracy(lab, ct.truth.array)
    lut = np.zeros((256, 3))
    for s in seg["segments"]:
        lut[s["labelValue"]] = s["color"]
    ni, nj, nk = ct.volume.size
    views = [
        ("axial slice k=%d", lambda a, n: a[n], nk // 2 + 10),
        ("coronal slice j=%d", lambda a, n: a[:, n, :], nj // 2),
        ("sagittal slice i=%d", lambda a, n: a[:, :, n], ni // 2 + 25),
    ]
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
    fig.suptitle(
        f"synthetic CT {ni}x{nj}x{nk} @ 1 mm, label map from `atlasseg segment default ct.nii.gz "
        f"--labelmap ct.seg.nrrd`: bone-voxel accuracy {score['accuracy']:.3f}",
        fontsize=10,
    )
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
    vol = Volume(
        np.round(thick).astype(np.int16),
        np.array([pixel_mm, pixel_mm, slice_mm]),
        origin,
        v.direction,
        units="HU",
        source=f"synthetic CT, {slice_mm:g} mm slices",
        modality="CT",
    )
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
    return {
        "distance median": float(np.median(dist)),
        "distance p90": float(np.percentile(dist, 90)),
        "normal median": float(np.median(ang)),
        "sloped normal median": float(np.median(ang[sloped])),
    }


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
    titles = {
        "before": "before: flying edges only",
        "after": (
            f"after (default): {p.thick_slice_iterations} windowed-sinc iterations\n"
            f"at passband (0.8 / 5)^2 = {(vol.spacing[0] / vol.spacing[2]) ** 2:.3g}"
        ),
    }
    pl = pv.Plotter(shape=(1, 3), window_size=(1800, 640), off_screen=True, border=False)
    for col, name in enumerate(("before", "after", "truth")):
        pl.subplot(0, col)
        mesh = skull if name == "truth" else runs[name][0]
        pl.add_mesh(
            mesh.to_pyvista().compute_normals(auto_orient_normals=True),
            color="ivory",
            smooth_shading=True,
            specular=0.3,
        )
        if name == "truth":
            text = "true skull surface"
        else:
            m = runs[name][1]
            text = (
                f"{titles[name]}\nnormals off the truth on sloped bone: {m['sloped normal median']:.1f} deg"
                f"\ndistance to the truth: median {m['distance median']:.2f}, 90% {m['distance p90']:.2f} mm"
            )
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
    if "--dicom" in sys.argv:
        print(dicom_table(big="--no-big" not in sys.argv))
    elif "--thick-picture" in sys.argv:
        print(thick_picture(sys.argv[sys.argv.index("--thick-picture") + 1]))
    elif "--picture" in sys.argv:
        print(picture(sys.argv[sys.argv.index("--picture") + 1]))
    else:
        print(run(quick="--quick" in sys.argv))
