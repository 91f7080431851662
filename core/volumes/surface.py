"""From a scan to a bone surface: threshold, keep the large components, flying edges.

The threshold is in the scan's units. CT in Hounsfield units defaults to
:data:`CT_BONE_HU` (300 HU: above soft tissue and blood, below cancellous and cortical bone);
data that is not in HU (e.g. uint8 micro-CT) defaults to Otsu's threshold of the histogram.

Bone voxels are those ``>= threshold``; their 26-connected components smaller than
``min_component_fraction`` of all bone voxels (noise, table, loose specks) are dropped, so
that separate pieces of real size (two hemimandibles) stay. The iso-surface at the threshold
is extracted by VTK's flying edges on the scan's own index grid and mapped to the scan's LPS
millimetres with its exact affine (oblique directions included), as Slicer writes models.
Optional windowed-sinc smoothing (volume preserving) and decimation to a target vertex
count follow (quadric clustering first for meshes far above the target, then quadric
decimation). The result is the same :class:`LabelledMesh` the mesh path uses.

Thick slices
------------
When the slice distance (the largest spacing) is more than ``thick_slice_ratio`` (default 2)
times the in-plane spacing (the larger of the other two), the iso-surface shows terraces, one
step per slice. By default such a surface is smoothed with the windowed-sinc filter,
``thick_slice_iterations`` (40) iterations at the passband ``(in-plane / slice distance)^2``
(0.0256 for 0.8 mm pixels and 5 mm slices): the lower the passband, the longer the
wavelength removed, so the terraces' wavelength, the slice distance, goes and the shape
stays. On a 5 mm-slice synthetic head CT (0.8 mm pixels) this takes the median deviation of
the surface normals from the true skull's on sloped bone from 12.2 to 8.9 degrees and the 90th
percentile distance to the true surface from 1.96 to 1.73 mm (``docs/thick_slices.png``,
``python -m benchmarks.bench_volume --thick-picture``).
Larger ``smooth_iterations`` or a lower ``smooth_passband`` given by the user win;
``thick_slice_iterations = 0`` turns it off.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass

import numpy as np

from atlasseg.core.fields import check_fields, param_field
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.progress import Progress
from atlasseg.core.threads import vtk_smp
from atlasseg.core.volumes.reading import Volume, VolumeError
from atlasseg.core.volumes.volume import bone_box

#: Default bone threshold for CT in Hounsfield units.
CT_BONE_HU = 300.0
#: Default target vertex count of the bone surface.
TARGET_POINTS = 150_000


@dataclass(frozen=True)
class SurfaceParams:
    """Options of :func:`iter_bone_surface` (the thick-slice rule: the module docstring)."""

    threshold: float | None = param_field(
        None,
        "value a bone voxel reaches; empty = 300 HU for CT, Otsu's threshold otherwise",
        "scan units",
        range=(None, None),
    )
    min_component_fraction: float = param_field(
        0.01,
        "bone components with fewer voxels than this fraction of all bone voxels are dropped",
        "fraction",
        range=(0.0, 1.0),
    )
    smooth_iterations: int = param_field(
        0,
        "windowed-sinc smoothing iterations of the bone surface (0 = none)",
        "iterations",
        range=(0, 1000),
    )
    smooth_passband: float = param_field(
        0.1, "windowed-sinc passband: lower removes longer wavelengths", "", range=(0.001, 2.0)
    )
    target_points: int = param_field(
        TARGET_POINTS,
        "decimate the bone surface to about this many vertices (0 = never)",
        "points",
        range=(0, None),
    )
    thick_slice_ratio: float = param_field(
        2.0,
        "slices farther apart than this many in-plane spacings are thick: their surface is "
        "smoothed at the slice distance",
        "x in-plane spacing",
        range=(1.0, None),
    )
    thick_slice_iterations: int = param_field(
        40,
        "windowed-sinc iterations for thick slices, at the passband (in-plane / slice distance)^2 (0 = off)",
        "iterations",
        range=(0, 1000),
    )

    def __post_init__(self) -> None:
        check_fields(self, "surface.")


@dataclass(frozen=True, eq=False)
class BoneSurface:
    """The bone surface of a scan and the voxels it encloses.

    mesh : LabelledMesh (unlabelled) in the scan's LPS millimetres.
    mask : (nk, nj, ni) bool, bone voxels (>= threshold) in the kept components.
    threshold : the threshold used; method : ``"given"``, ``"CT default"`` or ``"Otsu"``.
    components : (kept, total) 26-connected bone components.
    """

    mesh: LabelledMesh
    mask: np.ndarray
    threshold: float
    method: str
    components: tuple[int, int]

    def __repr__(self) -> str:
        return (
            f"BoneSurface(points={self.mesh.n_points}, threshold={self.threshold:g} ({self.method}), "
            f"bone voxels={int(self.mask.sum())}, components={self.components[0]}/{self.components[1]})"
        )


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of ``values`` (any shape): maximises the between-class variance."""
    values = np.asarray(values)
    if values.size > 4_000_000:  # a regular subsample is enough for a histogram
        values = values.ravel()[:: values.size // 4_000_000]
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        return lo
    if values.dtype.kind in "iu" and hi - lo < bins:
        edges = np.arange(lo, hi + 2) - 0.5
    else:
        edges = np.linspace(lo, hi, bins + 1)
    hist, edges = np.histogram(values, bins=edges)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist).astype(np.float64)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mu0 = m0 / np.maximum(w0, 1)
    mu1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    k = int(np.argmax(between[:-1]))
    return float(edges[k + 1])  # voxels >= this value are the upper class


def suggest_threshold(volume: Volume) -> tuple[float, str]:
    """(threshold, method): :data:`CT_BONE_HU` for HU data, else Otsu's threshold."""
    if volume.units == "HU":
        return CT_BONE_HU, "CT default"
    return otsu_threshold(volume.array), "Otsu"


def bone_mask(
    volume: Volume, threshold: float, min_component_fraction: float = 0.01
) -> tuple[np.ndarray, tuple[int, int]]:
    """(mask, (kept, total)): voxels >= threshold in 26-connected components of at least
    ``min_component_fraction`` of all such voxels. Raises :class:`VolumeError` when nothing
    or everything is above the threshold."""
    mask, comps, _ = _bone_mask(volume, threshold, min_component_fraction)
    return mask, comps


def _bone_mask(volume: Volume, threshold: float, min_component_fraction: float):
    """:func:`bone_mask` and the bounding box of the voxels above the threshold
    (:func:`atlasseg.core.volumes.volume.bone_box`): the components are labelled inside that
    box only (a head fills about a third of a clinical field of view), with the same result
    as on the whole volume."""
    from scipy import ndimage

    arr = volume.array
    above = arr >= threshold
    n_above = int(np.count_nonzero(above))
    if n_above == 0 or n_above >= 0.99 * arr.size:
        raise _threshold_error(volume, threshold, n_above)
    box = bone_box(above)
    sub = above[box]
    del above
    comp, n = ndimage.label(sub, structure=np.ones((3, 3, 3), dtype=bool))
    sizes = np.bincount(comp.ravel(), minlength=n + 1) if n > 1 else np.array([0, n_above])
    sizes[0] = 0
    keep = sizes >= max(min_component_fraction * n_above, 1)
    kept = int(keep.sum())
    mask = np.zeros(arr.shape, dtype=bool)
    mask[box] = sub if kept == n else keep[comp]
    del comp, sub
    return mask, (kept, int(n)), box


def _threshold_error(volume: Volume, threshold: float, n_above: int) -> VolumeError:
    """The one-line error for a threshold that no voxel, or nearly every voxel, reaches."""
    lo, hi = volume.value_range()
    sug, how = suggest_threshold(volume)
    unit = " HU" if volume.units == "HU" else ""
    name = volume.source or "the scan"
    tip = (
        f"the scan holds no surface at any threshold: every voxel is {lo:g}{unit}"
        if lo == hi
        else f"try a --threshold between {lo:g} and {hi:g}"
        if sug == threshold
        else f"try --threshold {sug:g} ({how})"
    )  # never the threshold that just failed
    if n_above == 0:
        return VolumeError(
            f"{name}: no voxel reaches the threshold {threshold:g}{unit} (values {lo:g} to {hi:g}); {tip}"
        )
    return VolumeError(
        f"{name}: the threshold {threshold:g}{unit} takes {n_above / volume.array.size:.1%} of "
        f"the volume (values {lo:g} to {hi:g}), no bone surface; {tip}"
    )


def iter_bone_surface(
    volume: Volume, params: SurfaceParams | None = None, **overrides
) -> Generator[Progress, None, BoneSurface]:
    """Yield :class:`Progress` while extracting the bone surface of ``volume``; return a
    :class:`BoneSurface`. Keyword overrides replace fields of ``params``."""
    from dataclasses import replace

    params = replace(params or SurfaceParams(), **overrides)
    if params.threshold is None:
        threshold, method = suggest_threshold(volume)
    else:
        threshold, method = float(params.threshold), "given"
    yield Progress("surface", 0.0, f"threshold {threshold:g} ({method})")
    mask, comps, box = _bone_mask(volume, threshold, params.min_component_fraction)
    yield Progress("surface", 0.3, f"{int(mask[box].sum())} bone voxels in {comps[0]} of {comps[1]} components")
    poly = _flying_edges(volume, mask, threshold, box)
    yield Progress("surface", 0.6, f"flying edges: {poly.GetNumberOfPoints()} vertices")
    iterations, passband, why = smoothing(volume, params)
    if iterations > 0:
        if why:
            yield Progress("surface", 0.7, why)
        poly = _smooth(poly, iterations, passband)
    if params.target_points and poly.GetNumberOfPoints() > params.target_points:
        poly = _decimate(poly, params.target_points)
        yield Progress("surface", 0.9, f"decimated to {poly.GetNumberOfPoints()} vertices")
    mesh = _to_mesh(poly, volume)
    yield Progress("surface", 1.0, f"bone surface: {mesh.n_points} vertices")
    return BoneSurface(mesh, mask, threshold, method, comps)


def thick_slices(volume: Volume, ratio: float) -> tuple[float, float] | None:
    """(slice distance, in-plane spacing) in mm when the largest spacing is more than
    ``ratio`` times the larger of the other two; None otherwise."""
    sp = np.sort(np.asarray(volume.spacing, dtype=np.float64))
    return (float(sp[2]), float(sp[1])) if sp[2] > ratio * sp[1] else None


def smoothing(volume: Volume, params: SurfaceParams) -> tuple[int, float, str]:
    """(iterations, passband, why) of the windowed-sinc smoothing :func:`iter_bone_surface`
    applies: the user's, or for thick slices (:func:`thick_slices`) at least
    ``thick_slice_iterations`` at a passband of at most (in-plane / slice distance)^2;
    ``why`` says so ('' when the user's smoothing is used as given)."""
    iterations, passband = int(params.smooth_iterations), float(params.smooth_passband)
    thick = thick_slices(volume, params.thick_slice_ratio) if params.thick_slice_iterations > 0 else None
    if thick is None:
        return iterations, passband, ""
    dz, dxy = thick
    iterations = max(iterations, int(params.thick_slice_iterations))
    passband = min(passband, max((dxy / dz) ** 2, 0.001))
    why = (
        f"thick slices ({dz:g} mm apart, {dz / dxy:.1f} x the in-plane {dxy:g} mm): windowed-sinc "
        f"smoothing, {iterations} iterations at passband {passband:.3g}"
    )
    return iterations, passband, why


def bone_surface(volume: Volume, params: SurfaceParams | None = None, on_event=None, **overrides) -> BoneSurface:
    """Blocking :func:`iter_bone_surface`."""
    from atlasseg.core.progress import run_to_end

    return run_to_end(iter_bone_surface(volume, params, **overrides), on_event)


def _flying_edges(volume: Volume, mask: np.ndarray, threshold: float, box=None):
    """Flying edges at ``threshold`` on the index grid, only around the kept components.

    Only the kept components' bounding box grown by one voxel is copied and contoured
    (``box`` holds them: :func:`atlasseg.core.volumes.volume.bone_box` of the voxels above the
    threshold): every cell with a corner at or above the threshold lies in it once the
    dropped components are below it. Its VTK extent is its place in the
    whole grid, so the vertices are the same as on the whole volume, in the same order."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    arr = volume.array
    below = arr.min()  # some voxel is below the threshold (bone_mask checked)
    box = box or (slice(None),) * 3  # the kept components lie inside it
    if not mask[box].any():
        raise VolumeError(f"{volume.source or 'the scan'}: no bone surface at the threshold {threshold:g}")
    grown = tuple(  # their own box (in box's frame), grown by one voxel in the whole grid's
        slice(max((b.start or 0) + g.start - 1, 0), min((b.start or 0) + g.stop + 1, n))
        for b, g, n in zip(box, bone_box(mask[box]), arr.shape)
    )
    sub = arr[grown]
    # the voxels of dropped components go below the threshold: they vanish, and the kept
    # components keep their sub-voxel interpolation (their neighbours are untouched)
    scal = sub.astype(np.float32) if sub.dtype.kind == "f" and sub.dtype != np.float32 else sub.copy()
    drop = sub >= threshold
    drop &= ~mask[grown]
    scal[drop] = below
    del drop
    # close the volume's border, so a skull cut by the field of view stays a closed surface
    for axis, (cut, n) in enumerate(zip(grown, arr.shape)):
        face = [slice(None)] * 3
        face[axis] = [i for i, edge in ((0, cut.start == 0), (-1, cut.stop == n)) if edge]
        scal[tuple(face)] = below
    img = vtk.vtkImageData()
    (k0, k1), (j0, j1), (i0, i1) = ((c.start, c.stop - 1) for c in grown)
    img.SetExtent(i0, i1, j0, j1, k0, k1)
    img.SetSpacing(1.0, 1.0, 1.0)
    img.SetOrigin(0.0, 0.0, 0.0)
    vals = numpy_to_vtk(np.ascontiguousarray(scal).ravel(), deep=False)
    img.GetPointData().SetScalars(vals)
    vtk_smp()
    fe = vtk.vtkFlyingEdges3D()
    fe.SetInputData(img)
    iso = float(np.ceil(threshold)) - 0.5 if arr.dtype.kind in "iu" else float(threshold)
    fe.SetValue(0, iso)
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.ComputeScalarsOff()
    fe.InterpolateAttributesOff()
    fe.Update()
    out = vtk.vtkPolyData()
    out.ShallowCopy(fe.GetOutput())
    del scal, vals
    if out.GetNumberOfPoints() == 0:
        raise VolumeError(f"{volume.source or 'the scan'}: no bone surface at the threshold {threshold:g}")
    return out


def _smooth(poly, iterations: int, passband: float):
    import vtk

    f = vtk.vtkWindowedSincPolyDataFilter()
    f.SetInputData(poly)
    f.SetNumberOfIterations(int(iterations))
    f.SetPassBand(float(passband))
    f.NormalizeCoordinatesOn()
    f.BoundarySmoothingOff()
    f.FeatureEdgeSmoothingOff()
    f.NonManifoldSmoothingOn()
    f.Update()
    return f.GetOutput()


def _decimate(poly, target_points: int):
    """Quadric decimation to about ``target_points``; larger meshes are first brought near
    the target by quadric clustering (linear time; quadric decimation alone
    takes 4 s CPU from 320k to 150k vertices, and minutes from millions)."""
    import vtk

    if poly.GetNumberOfPoints() > 1.5 * target_points:
        poly = _cluster(poly, int(1.5 * target_points))  # gives about 1.1-1.3 x the target
    n = poly.GetNumberOfPoints()
    if n <= target_points:
        return poly
    dec = vtk.vtkQuadricDecimation()
    dec.SetInputData(poly)
    dec.SetTargetReduction(max(0.0, min(0.99, 1.0 - target_points / n)))
    dec.VolumePreservationOn()
    dec.Update()
    return dec.GetOutput()


def _cluster(poly, target_points: int):
    """Quadric clustering on a grid whose bins hold about n / target vertices of the surface."""
    import vtk

    b = np.array(poly.GetBounds())
    extent = b[1::2] - b[0::2]
    bin_size = np.sqrt(poly.GetNumberOfPoints() / target_points)  # vertices per area ~ 1/bin^2
    divisions = np.maximum(1, np.ceil(extent / bin_size)).astype(int)
    q = vtk.vtkQuadricClustering()
    q.SetInputData(poly)
    q.AutoAdjustNumberOfDivisionsOff()
    q.SetNumberOfDivisions(*[int(d) for d in divisions])
    q.UseInputPointsOff()
    q.Update()
    return q.GetOutput()


def _to_mesh(poly, volume: Volume) -> LabelledMesh:
    from vtk.util.numpy_support import vtk_to_numpy

    ijk = vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    faces = vtk_to_numpy(poly.GetPolys().GetConnectivityArray()).astype(np.int64).reshape(-1, 3)
    used = np.zeros(len(ijk), dtype=bool)
    used[faces.ravel()] = True
    if not used.all():  # decimation can leave unused points
        remap = np.cumsum(used) - 1
        ijk, faces = ijk[used], remap[faces]
    return LabelledMesh(volume.world(ijk), faces, units="mm")  # the scan grid is in LPS mm


def read_scan_surface(
    path,
    *,
    series: str | None = None,
    downsample: int = 1,
    params: SurfaceParams | None = None,
    on_event=None,
    allow_gaps: bool = False,
):
    """Read a scan (DICOM folder or volume file) and extract its bone surface.

    Returns ``(volume, BoneSurface)``; ``surface.mesh`` is the patient for the pipeline."""
    from atlasseg.core.volumes.reading import read_volume

    volume = read_volume(path, series=series, downsample=downsample, allow_gaps=allow_gaps)
    return volume, bone_surface(volume, params, on_event=on_event)
