"""Checks that a scan file holds the data its header promises, and ITK's messages per call.

ITK readers fill what a file lacks with zeros and say nothing (a ``.nii.gz`` cut in half
reads as a volume whose last half is 0), so the files are checked before ITK reads them:

* ``.nii.gz`` / ``.gz``: the gzip stream is read to its end (a stream that ends early or
  fails its CRC is refused);
* NIfTI-1 and NIfTI-2: the payload must be at least ``vox_offset + voxels * bitpix / 8``
  bytes (after decompression);
* ``.mhd`` / ``.nhdr``: the data file named in the header must lie in the header's folder
  (``ElementDataFile = ../../etc/passwd`` is refused); uncompressed MetaImage data (``.mhd``
  or ``.mha``) must be as long as the header's size and type say.

:func:`itk_messages` collects the warnings ITK emits during one call (a Python
``SimpleITK.LoggerBase`` is installed for the call and the previous logger restored), so each
reader decides which of them mean lost data; nothing is muted globally.
"""

from __future__ import annotations

import contextlib
import gzip
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path

from atlasseg.core.volumes.volume import VolumeReadError

_CHUNK = 1 << 22
_NIFTI_EXT = (".nii", ".nii.gz")
#: ITK warning texts that mean voxels were not read (the rest become notes)
LOST_DATA_WORDS = (
    "truncat",
    "premature",
    "unexpected end",
    "end of file",
    "could not read",
    "cannot read",
    "failed to read",
    "only read",
    "not read completely",
)
_LOG_LOCK = threading.RLock()


def first_line(exc: BaseException) -> str:
    """The reason of an ITK/SimpleITK exception in one line (its ``Description:``)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in lines:  # ITK messages: "... Description: <the reason>"
        if "Description:" in ln:
            return ln.split("Description:", 1)[1].strip()
    return lines[-1] if lines else type(exc).__name__


# ---------------------------------------------------------------------------------------
# ITK messages
# ---------------------------------------------------------------------------------------
def _logger_class():
    import SimpleITK as sitk

    class _Collector(sitk.LoggerBase):
        def __init__(self) -> None:
            super().__init__()
            self.messages: list[str] = []

        def _add(self, text: str) -> None:
            text = " ".join(str(text).split())
            if text:
                self.messages.append(text)

        def DisplayText(self, text):  # noqa: N802 - ITK's names
            self._add(text)

        def DisplayErrorText(self, text):  # noqa: N802
            self._add(text)

        def DisplayWarningText(self, text):  # noqa: N802
            self._add(text)

        def DisplayGenericOutputText(self, text):  # noqa: N802
            self._add(text)

        def DisplayDebugText(self, text):  # noqa: N802
            pass

    return _Collector


@contextlib.contextmanager
def itk_messages() -> Iterator[list[str]]:
    """Collect ITK's warning and error texts emitted inside the block (one string each).

    The list is filled while the block runs; the previous global ITK logger and warning
    display are restored after it. Calls from several threads are serialised.
    """
    import SimpleITK as sitk

    with _LOG_LOCK:
        logger = _logger_class()()
        previous = logger.SetAsGlobalITKLogger()
        display = sitk.ProcessObject.GetGlobalWarningDisplay()
        sitk.ProcessObject.SetGlobalWarningDisplay(True)
        try:
            yield logger.messages
        finally:
            sitk.ProcessObject.SetGlobalWarningDisplay(display)
            previous.SetAsGlobalITKLogger()


def lost_data(messages: list[str]) -> str | None:
    """The first ITK message that says voxels were not read, or None."""
    for text in messages:
        low = text.lower()
        if any(word in low for word in LOST_DATA_WORDS):
            return text.split("): ", 1)[-1][:300]
    return None


# ---------------------------------------------------------------------------------------
# file completeness
# ---------------------------------------------------------------------------------------
def check_volume_file(path: str | os.PathLike) -> None:
    """Raise :class:`~atlasseg.core.volumes.volume.VolumeReadError` if ``path`` is a
    truncated gzip stream, a NIfTI file shorter than its header says, or a ``.mhd``/``.nhdr``
    whose data file is outside its folder or shorter than its header says."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith(".gz"):
        size = _gzip_length(path)
    else:
        size = path.stat().st_size
    if name.endswith(_NIFTI_EXT):
        _check_nifti(path, size)
    elif name.endswith((".mhd", ".nhdr", ".mha")):
        _check_detached(path)


def _gzip_length(path: Path) -> int:
    """Bytes of the whole decompressed gzip stream (read to its end, CRC checked)."""
    n = 0
    try:
        with gzip.open(path, "rb") as fh:
            while chunk := fh.read(_CHUNK):
                n += len(chunk)
    except EOFError:
        raise VolumeReadError(
            f"{path}: truncated: the gzip stream ends after {n} bytes, before its "
            "end marker (a partly copied or written file)"
        ) from None
    except (gzip.BadGzipFile, zlib.error) as exc:
        with open(path, "rb") as fh:
            if fh.read(2) != b"\x1f\x8b":
                raise VolumeReadError(f"{path}: cannot read: not gzip-compressed data") from None
        raise VolumeReadError(f"{path}: corrupt gzip data ({exc})") from None
    return n


def _nifti_header(path: Path) -> bytes:
    opener = gzip.open if path.name.lower().endswith(".gz") else open
    with opener(path, "rb") as fh:
        return fh.read(540)


def _check_nifti(path: Path, size: int) -> None:
    head = _nifti_header(path)
    for endian in "<>":
        if len(head) >= 348 and struct.unpack(endian + "i", head[:4])[0] == 348:
            dims = struct.unpack(endian + "8h", head[40:56])
            bitpix = struct.unpack(endian + "h", head[72:74])[0]
            offset = int(struct.unpack(endian + "f", head[108:112])[0])
            break
        if len(head) >= 540 and struct.unpack(endian + "i", head[:4])[0] == 540:
            dims = struct.unpack(endian + "8q", head[16:80])
            bitpix = struct.unpack(endian + "h", head[14:16])[0]
            offset = int(struct.unpack(endian + "q", head[168:176])[0])
            break
    else:
        raise VolumeReadError(f"{path}: not a NIfTI file (no NIfTI-1 or NIfTI-2 header)")
    ndim = int(dims[0])
    if not 1 <= ndim <= 7 or any(int(d) < 1 for d in dims[1 : ndim + 1]) or bitpix <= 0:
        raise VolumeReadError(f"{path}: corrupt NIfTI header (dim {list(dims)}, bitpix {bitpix})")
    voxels = 1
    for d in dims[1 : ndim + 1]:
        voxels *= int(d)
    need = max(offset, 348) + voxels * bitpix // 8
    if size < need:
        raise VolumeReadError(
            f"{path}: truncated: the header promises {voxels} voxels ({need} bytes with the header) "
            f"but the file holds {size} bytes"
        )


def _detached_fields(path: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    with open(path, "rb") as fh:
        text = fh.read(65536).decode("latin-1")
    for line in text.splitlines():
        if not line.strip():
            if path.name.lower().endswith(".nhdr"):
                break  # the end of a NRRD header
            continue
        for sep in (":=", "=", ":"):
            if sep in line:
                key, value = line.split(sep, 1)
                out.setdefault(key.strip().lower().replace(" ", ""), value.strip())
                break
        if "elementdatafile" in out:
            break  # a MetaImage header ends here (a .mha's voxels follow)
    return out


def _check_detached(path: Path) -> None:
    fields = _detached_fields(path)
    data = fields.get("elementdatafile") or fields.get("datafile") or ""
    if data.upper() == "LOCAL":
        _check_raw_length(path, fields, path, _local_offset(path))
        return
    if not data or data.upper() == "LIST" or "%" in data.split()[0]:
        return
    folder = path.parent.resolve()
    target = (path.parent / data).resolve()
    if folder != target.parent and folder not in target.parents:
        raise VolumeReadError(
            f"{path}: its data file {data!r} lies outside the header's folder; "
            "refused (move the data beside the header)"
        )
    if not target.is_file():
        raise VolumeReadError(f"{path}: its data file {data!r} does not exist")
    _check_raw_length(path, fields, target, 0)


def _local_offset(path: Path) -> int:
    """Where the voxels of a ``.mha`` start: after its ``ElementDataFile = LOCAL`` line."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    at = head.find(b"ElementDataFile")
    end = head.find(b"\n", at)
    return end + 1 if at >= 0 and end >= 0 else len(head)


_MET_BYTES = {
    "MET_UCHAR": 1,
    "MET_CHAR": 1,
    "MET_USHORT": 2,
    "MET_SHORT": 2,
    "MET_UINT": 4,
    "MET_INT": 4,
    "MET_FLOAT": 4,
    "MET_DOUBLE": 8,
    "MET_ULONG": 8,
    "MET_LONG": 8,
    "MET_ULONG_LONG": 8,
    "MET_LONG_LONG": 8,
}


def _check_raw_length(path: Path, fields: dict[str, str], target: Path, start: int) -> None:
    """Uncompressed MetaImage data (from byte ``start`` of ``target``) must hold DimSize x
    channels x the element's bytes."""
    if "dimsize" not in fields or path.name.lower().endswith(".nhdr"):
        return
    have = target.stat().st_size - start
    if fields.get("compresseddata", "false").lower() == "true":
        packed = fields.get("compresseddatasize", "")
        if packed.isdigit() and have < int(packed):
            raise VolumeReadError(
                f"{path}: truncated: its compressed data holds {have} bytes, the header says {packed}"
            )
        return
    per = _MET_BYTES.get(fields.get("elementtype", "").upper())
    try:
        dims = [int(v) for v in fields["dimsize"].split()]
        channels = int(fields.get("elementnumberofchannels", "1"))
        skip = max(int(fields.get("headersize", "0")), 0)
    except ValueError:
        return  # ITK refuses a malformed header itself
    if per is None:
        return
    voxels = 1
    for d in dims:
        voxels *= d
    need = skip + voxels * channels * per
    if have < need:
        raise VolumeReadError(
            f"{path}: truncated: its data file {target.name} holds {have} bytes, "
            f"the header's {' x '.join(map(str, dims))} voxels need {need}"
        )
