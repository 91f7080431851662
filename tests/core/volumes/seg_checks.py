"""What the DICOM SEG tests share: a label table, the test ball split into two labels, and a
SEG's frames put back on a label map's grid (tests/core/volumes/test_dicom_seg.py and
test_dicom_enhanced.py)."""

from __future__ import annotations

import numpy as np

from atlasseg.core.mesh import LabelTable
from tests.core.volumes.dicom_writer import CENTRE

TABLE = LabelTable.from_arrays(
    [3, 7, 9],
    ["frontal", "parietal left", "not present"],
    [(230, 200, 160), (40, 120, 220), (10, 200, 10)],
)


def labelled(vol):
    """The ball split in two: label 3 where x < the centre's, 7 elsewhere; 0 outside."""
    nk, nj, ni = vol.array.shape
    k, j, i = np.meshgrid(np.arange(nk), np.arange(nj), np.arange(ni), indexing="ij")
    x = vol.world(np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1))[:, 0].reshape(vol.array.shape)
    lab = np.where(x < CENTRE[0], 3, 7).astype(np.uint8)
    return vol.with_array(np.where(vol.array > 0, lab, 0).astype(np.uint8), units="label")


def frames_on_grid(path, labelmap) -> np.ndarray:
    """(nk, nj, ni) segment numbers of the SEG at ``path`` put back on ``labelmap``'s grid
    through the frames' own positions (which must lie on its planes)."""
    import highdicom as hd

    back = hd.seg.segread(path).get_volume(combine_segments=True, relabel=False)
    ours = labelmap.ijk_to_lps
    assert np.allclose(back.affine[:3, 1:3], ours[:3, [1, 0]], atol=1e-4)  # rows, columns
    assert np.allclose(np.abs(back.affine[:3, 0]), np.abs(ours[:3, 2]), atol=1e-4)  # the slice step
    full = np.zeros(labelmap.array.shape, dtype=np.uint16)
    for s, plane in enumerate(np.asarray(back.array)):
        ijk = labelmap.index((back.affine @ [s, 0, 0, 1])[:3][None])[0]
        k = int(round(ijk[2]))
        assert np.allclose(ijk, [0, 0, k], atol=1e-3)
        full[k] = plane
    return full
