"""The string arrays of a VTP file, checked before VTK reads it.

VTK's XML reader stores a ``vtkStringArray`` as NUL-terminated strings and trusts the count:
a NUL inside a name (or a corrupt block) gives more or fewer strings than
``NumberOfTuples`` declares, and the reader writes past its array (a segfault, rc 139, on
every later read). :func:`check_vtp_strings` decodes each ``<Array type="String">`` (ASCII,
inline base64, appended raw or base64; uncompressed, zlib, LZ4 or LZMA blocks) and refuses
the file unless it holds exactly the declared number of strings.
"""

from __future__ import annotations

import base64
import binascii
import lzma
import re
import struct
import zlib
from pathlib import Path

from atlasseg.core.errors import MeshReadError

_ATTR = re.compile(rb'([\w:]+)\s*=\s*"([^"]*)"')


def _attrs(tag: bytes) -> dict[bytes, bytes]:
    return dict(_ATTR.findall(tag))


class _Layout:
    """How the file encodes its binary blocks: header word type, byte order, compressor."""

    def __init__(self, root: dict[bytes, bytes]) -> None:
        self.word = "Q" if root.get(b"header_type", b"UInt32") == b"UInt64" else "I"
        self.order = ">" if root.get(b"byte_order") == b"BigEndian" else "<"
        self.size = struct.calcsize(self.word)
        self.compressor = root.get(b"compressor", b"").decode("ascii", "replace")

    def words(self, raw: bytes | memoryview, count: int) -> tuple[int, ...]:
        need = count * self.size
        if len(raw) < need:
            raise ValueError("block header ends early")
        return struct.unpack(f"{self.order}{count}{self.word}", raw[:need])

    def uncompress(self, blocks: list[bytes], sizes: list[int]) -> bytes:
        out = []
        for block, size in zip(blocks, sizes):
            if "ZLib" in self.compressor:  # at most size + 1 bytes: no bomb gets expanded
                data = zlib.decompressobj().decompress(block, size + 1)
            elif "LZMA" in self.compressor:
                data = lzma.LZMADecompressor().decompress(block, max_length=size + 1)
            elif "LZ4" in self.compressor:
                data = _lz4_uncompress(block, size)
            else:
                raise ValueError(f"unknown compressor {self.compressor!r}")
            if len(data) != size:
                raise ValueError("a compressed block has the wrong size")
            out.append(data)
        return b"".join(out)


def _lz4_uncompress(block: bytes, size: int) -> bytes:
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOCore import vtkLZ4DataCompressor

    if size > 255 * len(block) + 64:  # beyond LZ4's ratio: a corrupt size VTK would allocate
        raise ValueError("an LZ4 block declares more than it can hold")
    arr = vtkLZ4DataCompressor().Uncompress(block, len(block), size)
    if arr is None or arr.GetNumberOfTuples() != size:
        raise ValueError("an LZ4 block does not decompress")
    return vtk_to_numpy(arr).tobytes()


def _compressed_sizes(layout: _Layout, head: bytes | memoryview) -> tuple[int, list[int], list[int]]:
    """(header bytes, uncompressed sizes, compressed sizes) of a compressed block header."""
    (n_blocks,) = layout.words(head, 1)
    if n_blocks > 1 << 20:
        raise ValueError("implausible block count")
    words = layout.words(head, 3 + n_blocks)
    block, last = words[1], words[2]
    sizes = [block] * n_blocks
    if n_blocks and last:
        sizes[-1] = last
    return (3 + n_blocks) * layout.size, sizes, list(words[3:])


def _raw_block(layout: _Layout, data: bytes, pos: int) -> bytes:
    """The payload of the raw (unencoded) block at ``data[pos:]``."""
    view = memoryview(data)  # slices below copy nothing
    if not layout.compressor:
        (n,) = layout.words(view[pos : pos + 8], 1)
        payload = bytes(view[pos + layout.size : pos + layout.size + n])
        if len(payload) != n:
            raise ValueError("block ends early")
        return payload
    hsize, sizes, csizes = _compressed_sizes(layout, view[pos : pos + (3 + (1 << 20)) * layout.size])
    pos += hsize
    blocks = []
    for c in csizes:
        blocks.append(bytes(view[pos : pos + c]))
        pos += c
    return layout.uncompress(blocks, sizes)


def _b64(text) -> bytes:
    return base64.b64decode(bytes(text), validate=True)


def _b64_block(layout: _Layout, text: bytes, pos: int) -> bytes:
    """The payload of the base64 block starting at ``text[pos:]`` (inline or appended)."""
    view = memoryview(text)[pos:]  # appended base64 is contiguous: no copy of the rest
    first = _b64(view[: 8 if layout.size == 4 else 12])  # the first header word, whole
    if not layout.compressor:
        (n,) = layout.words(first, 1)
        chars = 4 * -(-(layout.size + n) // 3)
        raw = _b64(view[:chars])
        payload = raw[layout.size : layout.size + n]
        if len(payload) != n:
            raise ValueError("block ends early")
        return payload
    (n_blocks,) = layout.words(first, 1)
    head_chars = 4 * -(-((3 + n_blocks) * layout.size) // 3)
    _, sizes, csizes = _compressed_sizes(layout, _b64(view[:head_chars]))
    raw = _b64(view[head_chars : head_chars + 4 * -(-sum(csizes) // 3)])
    blocks, at = [], 0
    for c in csizes:
        blocks.append(raw[at : at + c])
        at += c
    return layout.uncompress(blocks, sizes)


def _string_payload(layout: _Layout, data: bytes, tag: re.Match, appended: tuple[int, bytes] | None) -> bytes:
    attrs = _attrs(tag.group(0))
    fmt = attrs.get(b"format", b"ascii")
    if fmt == b"appended":
        if appended is None:
            raise ValueError("appended array without AppendedData")
        start, encoding = appended
        offset = int(attrs.get(b"offset", b"-1"))
        if offset < 0:
            raise ValueError("bad offset")
        if encoding == b"raw":
            return _raw_block(layout, data, start + offset)
        return _b64_block(layout, data, start + offset)
    end = data.find(b"</Array>", tag.end())
    if end < 0:
        raise ValueError("no </Array>")
    content = data[tag.end() : end]
    if fmt == b"binary":
        return _b64_block(layout, re.sub(rb"\s+", b"", content), 0)
    codes = [int(t) for t in content.split()]
    if any(c < 0 or c > 255 for c in codes):
        raise ValueError("character codes outside 0..255")
    return bytes(codes)


def check_vtp_strings(path: Path, data: bytes) -> None:
    """Refuse (:class:`MeshReadError`) a VTP whose string arrays do not hold exactly the
    declared number of NUL-terminated strings, before VTK's reader trusts that count.

    Parameters
    ----------
    path : Path
        Named in the message.
    data : bytes
        The whole file.
    """
    cut = data.find(b"<AppendedData")
    header = data if cut < 0 else data[:cut]
    tags = list(re.finditer(rb'<Array\b[^>]*\btype="String"[^>]*>', header))
    if not tags:
        return
    root = re.search(rb"<VTKFile\b[^>]*>", header)
    layout = _Layout(_attrs(root.group(0)) if root else {})
    appended = None
    if cut >= 0:
        m = re.match(rb"<AppendedData\b[^>]*>\s*_", data[cut:])
        if m is not None:
            appended = (cut + m.end(), _attrs(m.group(0)).get(b"encoding", b"raw"))
    for tag in tags:
        attrs = _attrs(tag.group(0))
        name = attrs.get(b"Name", b"?").decode("utf-8", "replace")
        try:
            want = int(attrs.get(b"NumberOfTuples", b"0")) * int(attrs.get(b"NumberOfComponents", b"1"))
            payload = _string_payload(layout, data, tag, appended)
        except (ValueError, struct.error, zlib.error, lzma.LZMAError, binascii.Error):
            raise MeshReadError(f"{path}: corrupt VTP file: string array {name!r} cannot be decoded") from None
        got = payload.count(b"\0")
        if got != want or (payload and not payload.endswith(b"\0")):
            raise MeshReadError(
                f"{path}: corrupt VTP file: string array {name!r} holds {got} strings for {want} "
                "values (a NUL byte in a name?)"
            )
