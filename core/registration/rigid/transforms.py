"""Rotations and the closed-form similarity: unit quaternions, Horn's absolute orientation
(Horn 1987; Besl & McKay 1992) with Umeyama's scale, one problem or a batch of them, and the
principal frame of a cloud.

Every rotation here is proper (det = +1): the quaternion parametrisation cannot give a
reflection.
"""

from __future__ import annotations

import math

import numpy as np

from atlasseg.core.errors import RegistrationError
from atlasseg.core.geometry import check_points


def quaternion_to_matrix(q) -> np.ndarray:
    """(3, 3) rotation of the quaternion ``q = [q0, q1, q2, q3]`` (scalar first).

    ``q`` is normalised first; a zero quaternion raises :class:`atlasseg.core.errors.RegistrationError`.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    if q.shape != (4,):
        raise RegistrationError(f"a quaternion has 4 components, got shape {q.shape}")
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or norm == 0.0:
        raise RegistrationError("quaternion must be finite and non-zero")
    w, x, y, z = q / norm
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def matrix_to_quaternion(R) -> np.ndarray:
    """(4,) unit quaternion ``[q0, q1, q2, q3]`` with ``q0 >= 0`` of a (3, 3) rotation.

    Uses the eigenvector of Bar-Itzhack's symmetric 4x4 matrix, which also gives the nearest
    rotation's quaternion when ``R`` is slightly non-orthogonal. A matrix with det <= 0 (a
    reflection) raises :class:`atlasseg.core.errors.RegistrationError`.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise RegistrationError(f"rotation must be a finite (3, 3) matrix, got shape {R.shape}")
    if np.linalg.det(R) <= 0:
        raise RegistrationError("matrix is not a proper rotation (det <= 0: a reflection)")
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = R
    K = (
        np.array(
            [
                [xx + yy + zz, zy - yz, xz - zx, yx - xy],
                [zy - yz, xx - yy - zz, xy + yx, xz + zx],
                [xz - zx, xy + yx, yy - xx - zz, yz + zy],
                [yx - xy, xz + zx, yz + zy, zz - xx - yy],
            ]
        )
        / 3.0
    )
    _, vecs = np.linalg.eigh(K)
    q = vecs[:, -1]
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def _horn(src_c: np.ndarray, dst_c: np.ndarray, w: np.ndarray | None) -> tuple[np.ndarray, float]:
    """Rotation (3, 3) and ``sum w dst.(R src)`` for centred correspondences (Horn 1987)."""
    S = (src_c * w[:, None]).T @ dst_c if w is not None else src_c.T @ dst_c
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = S
    N = np.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )
    vals, vecs = np.linalg.eigh(N)
    return quaternion_to_matrix(vecs[:, -1]), float(vals[-1])


def similarity_from_correspondences(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, *, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Closed-form least-squares ``dst ~ s R src + t`` from paired points.

    The rotation is the unit quaternion that is the eigenvector of the largest eigenvalue
    of Horn's symmetric 4x4 matrix ``N`` (Horn 1987; Besl & McKay 1992), so it is always a
    proper rotation. With ``with_scale`` the scale is Umeyama's
    ``s = sum w dst'.(R src') / sum w |src'|^2`` (primes: centred on the weighted
    centroids), which is the least-squares scale for that rotation.

    Parameters
    ----------
    src, dst : (n, 3) float
        Paired points, n >= 3.
    weights : (n,) float >= 0, optional
    with_scale : bool

    Returns
    -------
    R : (3, 3) float64, det = +1
    t : (3,) float64
    s : float (1.0 when ``with_scale`` is False)
    """
    src = check_points(src, "src", error=RegistrationError)
    dst = check_points(dst, "dst", error=RegistrationError)
    if dst.shape != src.shape:
        raise RegistrationError(f"src and dst must both be (n, 3) with the same n, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise RegistrationError(f"need at least 3 correspondences, got {len(src)}")
    if weights is None:
        w = None
        mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(src),) or not np.isfinite(w).all() or (w < 0).any():
            raise RegistrationError("weights must be (n,) finite and >= 0")
        total = float(w.sum())
        if total <= 0:
            raise RegistrationError("weights sum to zero")
        w = w / total
        mu_s, mu_d = w @ src, w @ dst
    src_c = src - mu_s
    dst_c = dst - mu_d
    R, corr = _horn(src_c, dst_c, w)
    s = 1.0
    if with_scale:
        var = float(((src_c**2).sum(axis=1) * w).sum() if w is not None else (src_c**2).sum())
        if var <= 0:
            raise RegistrationError("source correspondences are all at one point: no scale")
        s = corr / var
        if not s > 0:
            raise RegistrationError("correspondences give a non-positive scale")
    t = mu_d - s * (R @ mu_s)
    return R, t, float(s)


def quaternions_to_matrices(q: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations of (K, 4) quaternions (scalar first, normalised here)."""
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack(
        [
            np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
        ],
        axis=1,
    )


def similarity_batch(src: np.ndarray, dst: np.ndarray, w: np.ndarray, with_scale: bool):
    """Weighted closed form (Horn's quaternion, Umeyama's scale) for K problems at once.

    src, dst : (K, n, 3); w : (K, n) >= 0 with positive row sums.
    Returns R (K, 3, 3), centroids mu_s, mu_d (K, 3) and s (K,).
    """
    w = w / w.sum(axis=1, keepdims=True)
    # batched matrix products (BLAS) rather than einsum: 3-4x faster for the part search's
    # thousand problems of a few hundred pairs
    mu_s = np.matmul(w[:, None], src)[:, 0]
    mu_d = np.matmul(w[:, None], dst)[:, 0]
    src_c = src - mu_s[:, None]
    S = np.matmul((w[:, :, None] * src_c).transpose(0, 2, 1), dst - mu_d[:, None])
    sxx, sxy, sxz = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    syx, syy, syz = S[:, 1, 0], S[:, 1, 1], S[:, 1, 2]
    szx, szy, szz = S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    N = np.stack(
        [
            np.stack([sxx + syy + szz, syz - szy, szx - sxz, sxy - syx], -1),
            np.stack([syz - szy, sxx - syy - szz, sxy + syx, szx + sxz], -1),
            np.stack([szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy], -1),
            np.stack([sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz], -1),
        ],
        axis=1,
    )
    vals, vecs = np.linalg.eigh(N)
    R = quaternions_to_matrices(vecs[:, :, -1])
    s = np.ones(len(w))
    if with_scale:
        var = np.einsum("kn,kn->k", w, (src_c**2).sum(axis=2))
        s = np.where(var > 0, vals[:, -1] / np.maximum(var, 1e-300), 1.0)
        s = np.where(s > 0, s, 1.0)
    return R, mu_s, mu_d, s


def principal_frame(points: np.ndarray) -> np.ndarray:
    """(3, 3) columns = principal axes (largest variance first), det = +1."""
    c = points - points.mean(axis=0)
    _, vecs = np.linalg.eigh(c.T @ c)
    E = vecs[:, ::-1].copy()
    if np.linalg.det(E) < 0:
        E[:, 2] *= -1
    return E
