"""Reading a checked DICOM series, resampled onto a regular grid when its slices are not one.

:func:`atlasseg.core.volumes.dicom.plan_grid` works out, from the slice headers only, the
order of the slices, the gantry tilt, the slice distances, the gaps and the grid the series is
read onto. :func:`read_dicom_series` reads the pixels with SimpleITK (which decodes the
compressed transfer syntaxes through GDCM) and, when the slices are not a regular grid,
resamples them (:func:`resample_slices`). The frames of an enhanced (multi-frame) CT file
are read by :func:`atlasseg.core.volumes.dicom_enhanced.read_frames`, sorted as the plan says,
and go through the same resampling.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from atlasseg.core.volumes.dicom import (
    MAX_INTERPOLATED_GAP,
    NATIVE_SYNTAXES,
    GridPlan,
    SeriesInfo,
    plan_grid,
    read_headers,
    syntax_name,
)
from atlasseg.core.volumes.volume import VolumeReadError


class DicomGeometryWarning(UserWarning):
    """A DICOM series was resampled (tilt, variable slice distance) or had slices missing."""


# ---------------------------------------------------------------------------------------
# resampling
# ---------------------------------------------------------------------------------------
def _shift_axis(a: np.ndarray, offset: float, n_out: int, axis: int) -> np.ndarray:
    """Values of ``a`` at index ``t + offset`` (t = 0 .. n_out - 1) along ``axis``, linear
    between samples, the edge value beyond the ends."""
    n = a.shape[axis]
    base = int(np.floor(offset + 1e-6))
    frac = offset - base
    t = np.arange(n_out) + base
    lo = np.take(a, np.clip(t, 0, n - 1), axis=axis)
    if frac < 1e-6:
        return lo
    hi = np.take(a, np.clip(t + 1, 0, n - 1), axis=axis)
    return lo + np.float32(frac) * (hi - lo)


def _sample(slice_: np.ndarray, offset: np.ndarray, shape: tuple[int, int], fill: float) -> np.ndarray:
    """(nj, ni) float32: ``slice_`` (rows, cols) sampled bilinearly at output pixel (j, i) ->
    input (j + offset[0], i + offset[1]); ``fill`` more than half a pixel outside it."""
    nj, ni = shape
    rows, cols = slice_.shape
    out = _shift_axis(slice_.astype(np.float32, copy=False), float(offset[0]), nj, 0)
    out = _shift_axis(out, float(offset[1]), ni, 1)
    jj = np.arange(nj) + offset[0]
    ii = np.arange(ni) + offset[1]
    out[(jj < -0.5) | (jj > rows - 0.5), :] = fill
    out[:, (ii < -0.5) | (ii > cols - 0.5)] = fill
    return out


def _fill_planes(stack: np.ndarray, plan: GridPlan, out: np.ndarray, planes: range) -> None:
    """Compute output planes ``planes`` of :func:`resample_slices` into ``out``."""
    _, nj, ni = out.shape
    step = plan.geometry.median_distance
    fill = float(stack.min())
    limits = np.iinfo(stack.dtype) if stack.dtype.kind in "iu" else None
    cache: dict[int, np.ndarray] = {}

    def sampled(m: int) -> np.ndarray:
        if m not in cache:
            if len(cache) > 2:
                cache.pop(min(cache))
            offset = np.array(
                [
                    (plan.corner[1] - plan.v[m]) / plan.pixel[1],
                    (plan.corner[0] - plan.u[m]) / plan.pixel[0],
                ]
            )
            cache[m] = _sample(stack[m], offset, (nj, ni), fill)
        return cache[m]

    s, last = plan.s, len(plan.s) - 1
    for k in planes:
        at = k * step
        a = int(np.clip(np.searchsorted(s, at, side="right") - 1, 0, last - 1))
        w = float(np.clip((at - s[a]) / (s[a + 1] - s[a]), 0.0, 1.0))
        if w < 1e-6:
            plane = sampled(a)
        elif w > 1 - 1e-6:
            plane = sampled(a + 1)
        else:
            plane = sampled(a) + np.float32(w) * (sampled(a + 1) - sampled(a))
        if limits is not None:
            plane = np.clip(np.rint(plane), limits.min, limits.max)
        out[k] = plane


def resample_slices(stack: np.ndarray, plan: GridPlan) -> np.ndarray:
    """Resample sorted slices ``stack`` (n, rows, cols) onto ``plan``'s regular grid.

    Returns (nk, nj, ni) of ``stack``'s dtype (integers rounded): each output voxel's point
    is projected along the normal onto the two slices around it, sampled bilinearly in each
    and blended linearly by distance; outside every slice the value is the stack's minimum.
    Large grids are filled in blocks of planes on :func:`atlasseg.core.threads.n_threads`
    threads (a private pool: the caller may itself run on the shared one)."""
    from concurrent.futures import ThreadPoolExecutor
    from itertools import pairwise

    from atlasseg.core.threads import n_threads

    ni, nj, nk = plan.geometry.grid_size
    out = np.empty((nk, nj, ni), dtype=stack.dtype)
    workers = min(n_threads(), max(nk // 16, 1)) if out.size > 4_000_000 else 1
    if workers == 1:
        _fill_planes(stack, plan, out, range(nk))
        return out
    edges = np.linspace(0, nk, workers + 1).astype(int)
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="atlasseg-dicom") as ex:
        jobs = [ex.submit(_fill_planes, stack, plan, out, range(lo, hi)) for lo, hi in pairwise(edges)]
        for job in jobs:
            job.result()
    return out


# ---------------------------------------------------------------------------------------
# reading a series
# ---------------------------------------------------------------------------------------
def refuse_large_gaps(folder, info: SeriesInfo) -> None:
    """Refuse, in one line naming it, a gap of more than :data:`MAX_INTERPOLATED_GAP` slices."""
    for g in info.geometry.gaps if info.geometry else ():
        if g.missing > MAX_INTERPOLATED_GAP:
            raise VolumeReadError(
                f"{folder}: DICOM series {info.uid}: {g.missing} slices missing between "
                f"{Path(g.files[0]).name} and {Path(g.files[1]).name} ({g.distance:.3g} mm apart where "
                f"{g.expected:.3g} mm was expected); --allow-gaps interpolates across it"
            )


def _read_pixels(folder, info: SeriesInfo, files: tuple[str, ...]):
    """The slices as one SimpleITK image, in ``files``' order, ITK's messages checked."""
    import SimpleITK as sitk

    from atlasseg.core.volumes.checks import first_line, itk_messages, lost_data

    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(list(files))
    compressed = info.transfer_syntax and info.transfer_syntax not in NATIVE_SYNTAXES
    how = f" ({syntax_name(info.transfer_syntax)} pixel data)" if compressed else ""
    with itk_messages() as messages:
        try:
            img = reader.Execute()
        except RuntimeError as exc:
            raise VolumeReadError(f"{folder}: cannot read DICOM series {info.uid}{how}: {first_line(exc)}") from None
    messages = [m for m in messages if "non uniform sampling" not in m.lower()]
    bad = lost_data(messages)
    if bad is not None:
        raise VolumeReadError(f"{folder}: DICOM series {info.uid}{how} lost data on reading: {bad}")
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise VolumeReadError(f"{folder}: DICOM series {info.uid}: colour pixels; a scan has one value per voxel")
    return img, tuple(messages)


def read_dicom_series(folder: str | os.PathLike, info: SeriesInfo, *, allow_gaps: bool = False):
    """Read one checked series (from :func:`atlasseg.core.volumes.dicom.choose_series`).

    Returns ``(image, notes)``: a 3-D SimpleITK image on a regular grid (the slices, or an
    enhanced instance's frames, as stored when they are one; resampled by
    :func:`resample_slices` otherwise) and the
    sentences to report (the resampling, ITK's warnings). Resampling and interpolated gaps
    are also warned (:class:`DicomGeometryWarning`). A gap of more than
    :data:`MAX_INTERPOLATED_GAP` slices is refused unless ``allow_gaps``."""
    import SimpleITK as sitk

    if not allow_gaps:
        refuse_large_gaps(folder, info)
    heads = list(info.headers) or [h for f in info.files for h in read_headers(f) or ()]
    plan = plan_grid(heads)
    if heads[0].frame:
        return _read_frames(folder, info, [heads[i] for i in plan.order], plan)
    img, notes = _read_pixels(folder, info, plan.files)
    if tuple(img.GetSize()) != (heads[0].columns, heads[0].rows, len(heads)):
        raise VolumeReadError(
            f"{folder}: DICOM series {info.uid}: read {img.GetSize()} voxels, "
            f"its headers say {heads[0].columns} x {heads[0].rows} x {len(heads)}"
        )
    if not plan.geometry.resampled:
        return img, notes
    return _on_grid(folder, info, sitk.GetArrayFromImage(img), plan, notes)


def _on_grid(folder, info: SeriesInfo, stack: np.ndarray, plan: GridPlan, notes: tuple[str, ...]):
    """(image, notes) of sorted slices ``stack`` (n, rows, cols) on ``plan``'s grid: as they
    are on a regular one, resampled (and said in a warning) otherwise."""
    import SimpleITK as sitk

    out = sitk.GetImageFromArray(resample_slices(stack, plan) if plan.geometry.resampled else stack)
    out.SetSpacing([float(x) for x in plan.geometry.grid_spacing])
    out.SetOrigin([float(x) for x in plan.origin])
    out.SetDirection([float(x) for x in plan.axes.ravel()])
    if not plan.geometry.resampled:
        return out, notes
    line = f"{folder}: DICOM series {info.uid}: {plan.geometry.describe()}"
    warnings.warn(line, DicomGeometryWarning, stacklevel=4)
    return out, (line,) + notes


def _read_frames(folder, info: SeriesInfo, heads: list, plan: GridPlan):
    """(image, notes) of an enhanced multi-frame instance: ``heads`` its frames, sorted."""
    from atlasseg.core.volumes.dicom_enhanced import read_frames

    try:
        stack = read_frames(heads, syntax_name(info.transfer_syntax))
    except VolumeReadError as exc:
        raise VolumeReadError(f"{folder}: DICOM series {info.uid}: {exc}") from None
    kind = "multi-frame" if len(info.files) == 1 else f"multi-frame in {len(info.files)} files"
    note = f"{folder}: DICOM series {info.uid}: {len(heads)} frames of one {kind} image, sorted along the slice normal"
    return _on_grid(folder, info, stack, plan, (note,))
