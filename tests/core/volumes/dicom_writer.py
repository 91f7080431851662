"""DICOM series with known geometry, written slice by slice with pydicom.

The object is a ball of bone: the value at an LPS point ``x`` is ``100 * (R - |x - C|)`` HU
clipped to +-1000 (a signed-distance ramp 10 mm wide on each side), so a slice sampled anywhere
knows exactly where the surface is, and the 0 HU isosurface of a correctly resampled volume
is the sphere ``|x - C| = R``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CENTRE = np.array([3.0, 30.0, 36.0])
RADIUS = 16.0
CT_IMAGE = "1.2.840.10008.5.1.4.1.1.2"
SECONDARY_CAPTURE = "1.2.840.10008.5.1.4.1.1.7"


def ball_hu(points: np.ndarray, centre=CENTRE, radius: float = RADIUS) -> np.ndarray:
    """(n,) int16 HU of the ball at (n, 3) LPS points."""
    r = np.linalg.norm(np.asarray(points, dtype=np.float64) - centre, axis=1)
    return np.clip(np.rint(100.0 * (radius - r)), -1000, 1000).astype(np.int16)


def tilted_positions(z_steps, tilt_deg: float, origin=(-29.5, 2.0, 0.0)):
    """((n, 3) positions, (6,) orientation) of a gantry-tilted axial series: the table moves
    along z by ``z_steps`` (n - 1 values, mm) and the image plane is tilted by ``tilt_deg``
    about the patient's x axis (so the column direction is (0, cos t, sin t))."""
    t = np.radians(tilt_deg)
    iop = np.array([1.0, 0.0, 0.0, 0.0, np.cos(t), np.sin(t)])
    z = np.concatenate([[0.0], np.cumsum(z_steps)])
    pos = np.asarray(origin, dtype=np.float64)[None, :] + z[:, None] * np.array([0.0, 0.0, 1.0])
    return pos, iop


def slice_points(position, iop, rows: int, cols: int, pixel=(1.0, 1.0)) -> np.ndarray:
    """(rows * cols, 3) LPS points of a slice's pixels, row-major (j, then i)."""
    row, col = np.asarray(iop[:3]), np.asarray(iop[3:])
    j, i = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    return np.asarray(position)[None, :] + (i.ravel() * pixel[1])[:, None] * row + (j.ravel() * pixel[0])[:, None] * col


def write_slice(
    path,
    pixels: np.ndarray,
    *,
    position,
    iop,
    series_uid: str,
    number: int,
    pixel=(1.0, 1.0),
    image_type=("ORIGINAL", "PRIMARY", "AXIAL"),
    sop_class=CT_IMAGE,
    modality="CT",
    description="phantom",
    tilt_deg: float = 0.0,
) -> Path:
    """Write one slice (``pixels`` (rows, cols) int16, or (rows, cols, 3) uint8 for RGB)."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian

    sop_uid = f"{series_uid}.{number}"
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = sop_class, sop_uid
    ds.Modality, ds.SeriesDescription, ds.ImageType = modality, description, list(image_type)
    ds.PatientName, ds.PatientID = "Phantom^Ball", "P1"
    ds.StudyInstanceUID, ds.SeriesInstanceUID = series_uid + ".0", series_uid
    ds.FrameOfReferenceUID = series_uid + ".9"
    ds.StudyDate, ds.StudyTime, ds.StudyID, ds.SeriesNumber = "20260101", "120000", "1", 1
    ds.InstanceNumber = number
    ds.ImagePositionPatient = [f"{v:.6f}" for v in position]
    ds.ImageOrientationPatient = [f"{v:.8f}" for v in iop]
    ds.PixelSpacing = [f"{v:g}" for v in pixel]
    ds.GantryDetectorTilt = f"{tilt_deg:g}"
    ds.Rows, ds.Columns = pixels.shape[:2]
    if pixels.ndim == 3:
        ds.SamplesPerPixel, ds.PhotometricInterpretation, ds.PlanarConfiguration = 3, "RGB", 0
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
        ds.PixelData = np.ascontiguousarray(pixels, dtype=np.uint8).tobytes()
    else:
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleIntercept, ds.RescaleSlope = "0", "1"
        ds.PixelData = np.ascontiguousarray(pixels, dtype="<i2").tobytes()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.save_as(path, enforce_file_format=True)
    return path


def write_series(
    folder,
    positions,
    iop,
    *,
    rows: int = 64,
    cols: int = 64,
    pixel=(1.0, 1.0),
    series_uid: str = "1.2.826.0.1.3680043.9.7.1",
    tilt_deg: float = 0.0,
    seed: int = 0,
    **kw,
) -> list[Path]:
    """Write the ball sampled on each slice; files in shuffled order. Returns them in slice order."""
    folder = Path(folder)
    names = np.random.default_rng(seed).permutation(len(positions))
    files = []
    for k, pos in enumerate(positions):
        pix = ball_hu(slice_points(pos, iop, rows, cols, pixel)).reshape(rows, cols)
        files.append(
            write_slice(
                folder / f"IM{names[k]:04d}.dcm",
                pix,
                position=pos,
                iop=iop,
                series_uid=series_uid,
                number=k + 1,
                pixel=pixel,
                tilt_deg=tilt_deg,
                **kw,
            )
        )
    return files


def surface_error(volume, centre=CENTRE, radius: float = RADIUS) -> np.ndarray:
    """(n,) distances (mm) of the 0 HU crossings between neighbouring voxels along i, j and k
    from the true sphere."""
    arr = volume.array.astype(np.float64)
    pts = []
    nk, nj, ni = arr.shape
    k, j, i = np.meshgrid(np.arange(nk), np.arange(nj), np.arange(ni), indexing="ij")
    idx = np.stack([i, j, k], axis=-1).astype(np.float64)
    for axis in range(3):  # array axes k, j, i
        a = np.moveaxis(arr, axis, 0)
        ia = np.moveaxis(idx, axis, 0)
        v0, v1 = a[:-1], a[1:]
        cross = (v0 > 0) != (v1 > 0)
        # only crossings inside the ramp (both values measured, neither clipped at the edge)
        cross &= (np.abs(v0) < 1000) & (np.abs(v1) < 1000)
        f = (v0[cross] / (v0[cross] - v1[cross]))[:, None]
        pts.append(ia[:-1][cross] + f * (ia[1:][cross] - ia[:-1][cross]))
    world = volume.world(np.concatenate(pts))
    return np.abs(np.linalg.norm(world - centre, axis=1) - radius)


def centroid(volume) -> np.ndarray:
    """(3,) LPS centroid of the voxels above 0 HU."""
    k, j, i = np.nonzero(volume.array > 0)
    return volume.world(np.stack([i, j, k], axis=1)).mean(axis=0)
