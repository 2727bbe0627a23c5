"""The paper's six feature maps (III-C) of a submap, compiled with numba point by point.

For each point p and its M nearest neighbours (p itself included, reference M = 100):
- geometry quantity: distances from p to its M - 1 neighbours;
- normal quantity: 1 - 2 arccos(|n . n_i|) / pi for the M - 1 neighbours (sign-free, as the
  authors' code; normals from a PCA plane fit of the neighbourhood);
- curvature quantity: the curvature of all M points, either `surface_variation`
  (lambda_min / sum(lambda), the authors' code) or `quadric` (the paper's Eq. (4), from a
  least-squares fit of z = a x^2 + b y^2 + c xy + d x + e y + f in the local PCA frame).
Each map is the per-point mean and variance (ddof = 1) of one quantity:
G_mu, G_var, N_mu, N_var, C_mu, C_var.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import TYPE_CHECKING

import numba
import numpy as np

from bathyslam.pcss.buckets import PlanBuckets

if TYPE_CHECKING:
    from bathyslam.pcss.nearest import NearestCells, PlanCells

MAP_NAMES = ("G_mu", "G_var", "N_mu", "N_var", "C_mu", "C_var")
# where the cubic's arccos loses digits (its argument near 1: the two smallest eigenvalues
# meet, a neighbourhood that is a line or a ball) eigh decides
HARD_R = 1 - 1e-6


@dataclass(frozen=True)
class FeatureMaps:
    """Six feature maps of one cloud: `maps[:, k]` belongs to MAP_NAMES[k]; for the nearest
    pairing, its search's cells too (`nearest.nearest_cells`), made with the maps."""

    points: np.ndarray  # (n, 3)
    maps: np.ndarray  # (n, 6)
    cells: PlanCells | NearestCells | None = None

    def __getitem__(self, name: str) -> np.ndarray:
        return self.maps[:, MAP_NAMES.index(name)]


def symmetric(c: np.ndarray) -> np.ndarray:
    """(n, 3, 3) matrices from their upper triangles (n, 6)."""
    rows, cols = np.triu_indices(3)
    out = np.empty((len(c), 3, 3))
    out[:, rows, cols] = c
    out[:, cols, rows] = c
    return out


def smallest_eigenpair(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenvalue (n,) and a unit eigenvector of it (n, 3) of symmetric 3x3
    matrices given by their upper triangles (n, 6) (`_eigenpair` row by row)."""
    c = np.ascontiguousarray(c, dtype=np.float64)
    low, vector = np.empty(len(c)), np.empty((len(c), 3))
    _eigenpairs(c, low, vector)
    return low, vector


@numba.njit(cache=True, nogil=True)
def _eigenpairs(c, low, vector):
    for i in range(c.shape[0]):
        low[i] = _eigenpair(c[i], vector[i])


@numba.njit(cache=True, nogil=True)
def _eigenpair(c, vector):
    """The smallest eigenvalue of the symmetric 3x3 matrix with upper triangle c (xx, xy,
    xz, yy, yz, zz), its unit eigenvector written to `vector`. Closed form, 7x faster than
    eigh: the eigenvalue from the trigonometric solution of the characteristic cubic, the
    vector as the longest cross product of two rows of C - lambda I; eigh where the cubic
    loses digits (r > HARD_R, or a matrix with one eigenvalue)."""
    a00, a01, a02, a11, a12, a22 = c[0], c[1], c[2], c[3], c[4], c[5]
    mean = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - mean, a11 - mean, a22 - mean
    p = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
           + a02 * (a01 * a12 - b11 * a02))
    r = det / (2 * p ** 3) if p > 0 else np.nan
    if not r < HARD_R:
        m = np.array([[a00, a01, a02], [a01, a11, a12], [a02, a12, a22]])
        w, v = np.linalg.eigh(m)
        vector[:] = v[:, 0]
        return w[0]
    low = mean + 2 * p * math.cos(math.acos(max(r, -1.0)) / 3 + 2 * math.pi / 3)
    r0x, r0y, r0z = a00 - low, a01, a02
    r1x, r1y, r1z = a01, a11 - low, a12
    r2x, r2y, r2z = a02, a12, a22 - low
    best = -1.0
    for u, v in ((0, 1), (0, 2), (1, 2)):
        ux, uy, uz = (r0x, r0y, r0z) if u == 0 else (r1x, r1y, r1z)
        vx, vy, vz = (r1x, r1y, r1z) if v == 1 else (r2x, r2y, r2z)
        cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        length = math.sqrt(cx * cx + cy * cy + cz * cz)
        if length > best:
            best = length
            vector[0], vector[1], vector[2] = cx, cy, cz
    vector /= best
    return low


@numba.njit(cache=True, nogil=True)
def _plane_fits(points, nbr, centre, cov, normals, curv, fit):
    """Per point: the covariance (ddof = 0) of its neighbourhood nbr[i] as an upper
    triangle, and with `fit`, its normal and surface variation lambda_min / trace.

    Moments about the cloud's centre, E[x x^T] - E[x] E[x]^T, which cancels little: on the
    demo's keyframes the maps agree with the centred two-pass computation to 1e-7."""
    M = nbr.shape[1]
    for i in range(points.shape[0]):
        sx = sy = sz = sxx = sxy = sxz = syy = syz = szz = 0.0
        for j in range(M):
            p = nbr[i, j]
            x, y, z = points[p, 0] - centre[0], points[p, 1] - centre[1], points[p, 2] - centre[2]
            sx += x
            sy += y
            sz += z
            sxx += x * x
            sxy += x * y
            sxz += x * z
            syy += y * y
            syz += y * z
            szz += z * z
        mx, my, mz = sx / M, sy / M, sz / M
        c = cov[i]
        c[0], c[1], c[2] = sxx / M - mx * mx, sxy / M - mx * my, sxz / M - mx * mz
        c[3], c[4], c[5] = syy / M - my * my, syz / M - my * mz, szz / M - mz * mz
        if fit:
            low = _eigenpair(c, normals[i])
            curv[i] = low / max(c[0] + c[3] + c[5], 1e-300)


@numba.njit(cache=True, nogil=True)
def _statistics(d2, nbr, normals, curv, maps):
    """The six maps: per point the mean and variance (ddof = 1) of the distances and the
    normal quantity over its M - 1 neighbours (nbr[i, 0] is itself) and of the curvature
    over all M."""
    M = nbr.shape[1]
    buf = np.empty(M)
    for i in range(nbr.shape[0]):
        for j in range(1, M):
            buf[j] = math.sqrt(d2[i, j])
        maps[i, 0], maps[i, 1] = _mean_var(buf, 1, M)
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        for j in range(1, M):
            p = nbr[i, j]
            cos = min(abs(nx * normals[p, 0] + ny * normals[p, 1] + nz * normals[p, 2]), 1.0)
            buf[j] = 1.0 - 2.0 * _acos(cos) / math.pi
        maps[i, 2], maps[i, 3] = _mean_var(buf, 1, M)
        for j in range(M):
            buf[j] = curv[nbr[i, j]]
        maps[i, 4], maps[i, 5] = _mean_var(buf, 0, M)


@numba.njit(cache=True, nogil=True)
def _mean_var(x, start, stop):
    """Mean and variance (ddof = 1) of x[start:stop], in two passes as np.var."""
    total = 0.0
    for j in range(start, stop):
        total += x[j]
    mean = total / (stop - start)
    dev = 0.0
    for j in range(start, stop):
        dev += (x[j] - mean) * (x[j] - mean)
    return mean, dev / (stop - start - 1)


# fdlibm's minimax rational approximation of asin (e_acos.c): acos within 1 ulp, 5x faster
# than libm's, which the normal quantity calls M - 1 times a point
_P = (1.66666666666666657415e-01, -3.25565818622400915405e-01, 2.01212532134862925881e-01,
      -4.00555345006794114027e-02, 7.91534994289814532176e-04, 3.47933107596021167570e-05)
_Q = (-2.40339491173441421878e+00, 2.02094576023350569471e+00, -6.88283971605453293030e-01,
      7.70381505559019352791e-02)
_PIO2_HI, _PIO2_LO = 1.57079632679489655800e+00, 6.12323399573676603587e-17


@numba.njit(cache=True, nogil=True, inline="always")
def _ratio(z):
    p = z * (_P[0] + z * (_P[1] + z * (_P[2] + z * (_P[3] + z * (_P[4] + z * _P[5])))))
    q = 1.0 + z * (_Q[0] + z * (_Q[1] + z * (_Q[2] + z * _Q[3])))
    return p / q


@numba.njit(cache=True, nogil=True, inline="always")
def _acos(x):
    """acos of x in [0, 1]."""
    if x < 0.5:
        return _PIO2_HI - (x - (_PIO2_LO - x * _ratio(x * x)))
    z = (1.0 - x) * 0.5
    s = math.sqrt(z)
    return 2.0 * (s + s * _ratio(z))


@numba.njit(cache=True, nogil=True)
def _quadrics(points, nbr, eigvecs, curv):
    """Paper Eq. (4): rho = ((1+d^2)a + (1+e^2)b - 4abc) / (1+d^2+e^2)^(3/2) per point,
    with z = a x^2 + b y^2 + c xy + d x + e y + f fitted over its neighbourhood nbr[i] in
    its PCA frame eigvecs[i] (z = normal), by the normal equations.

    The normal is turned to point up; the formula as printed (its abc term) still depends on
    the signs of the tangent axes, so unlike surface variation it is not rotation invariant.
    """
    M = nbr.shape[1]
    AtA, Atz, row = np.empty((6, 6)), np.empty(6), np.empty(6)
    frame = np.empty((3, 3))
    for i in range(points.shape[0]):
        # orient the frame: normal up (seabed seen from above), tangents right-handed about it
        frame[:] = eigvecs[i] * (-1.0 if eigvecs[i, 2, 0] < 0 else 1.0)
        frame[0, 1] = frame[1, 0] * frame[2, 2] - frame[2, 0] * frame[1, 2]  # normal x major
        frame[1, 1] = frame[2, 0] * frame[0, 2] - frame[0, 0] * frame[2, 2]
        frame[2, 1] = frame[0, 0] * frame[1, 2] - frame[1, 0] * frame[0, 2]
        AtA[:] = 0.0
        Atz[:] = 0.0
        for j in range(M):
            p = nbr[i, j]
            dx, dy, dz = (points[p, 0] - points[i, 0], points[p, 1] - points[i, 1],
                          points[p, 2] - points[i, 2])
            z = dx * frame[0, 0] + dy * frame[1, 0] + dz * frame[2, 0]
            y = dx * frame[0, 1] + dy * frame[1, 1] + dz * frame[2, 1]
            x = dx * frame[0, 2] + dy * frame[1, 2] + dz * frame[2, 2]
            row[0], row[1], row[2], row[3], row[4], row[5] = x * x, y * y, x * y, x, y, 1.0
            for u in range(6):
                Atz[u] += row[u] * z
                for v in range(u, 6):
                    AtA[u, v] += row[u] * row[v]
        scale = (AtA[0, 0] + AtA[1, 1] + AtA[2, 2] + AtA[3, 3] + AtA[4, 4] + AtA[5, 5]) * 1e-12
        for u in range(6):
            AtA[u, u] += scale
            for v in range(u):
                AtA[u, v] = AtA[v, u]
        a, b, c, d, e = _solve(AtA, Atz)[:5]
        curv[i] = ((1 + d * d) * a + (1 + e * e) * b - 4 * a * b * c) / (1 + d * d + e * e) ** 1.5


@numba.njit(cache=True, nogil=True)
def _solve(A, b):
    """x with A x = b for a small square A, by Gaussian elimination with partial pivoting
    (LAPACK's gesv, without its call: 8,192 6x6 solves took 16 ms through np.linalg.solve);
    A and b are overwritten."""
    n = b.shape[0]
    for col in range(n):
        pivot = col
        for r in range(col + 1, n):
            if abs(A[r, col]) > abs(A[pivot, col]):
                pivot = r
        if pivot != col:
            for c in range(n):
                A[col, c], A[pivot, c] = A[pivot, c], A[col, c]
            b[col], b[pivot] = b[pivot], b[col]
        for r in range(col + 1, n):
            f = A[r, col] / A[col, col]
            for c in range(col + 1, n):
                A[r, c] -= f * A[col, c]
            b[r] -= f * b[col]
    x = np.empty(n)
    for r in range(n - 1, -1, -1):
        total = b[r]
        for c in range(r + 1, n):
            total -= A[r, c] * x[c]
        x[r] = total / A[r, r]
    return x


def feature_maps(points: np.ndarray, config=None) -> FeatureMaps:
    """The six feature maps of an (N, 3) cloud with a `PcssConfig` (default: the paper's
    settings, M = 100 and surface variation)."""
    from bathyslam.config import PcssConfig

    cfg = config or PcssConfig()
    return compute_maps(points, cfg.neighbours, cfg.curvature)


def compute_maps(points: np.ndarray, neighbours: int = 100,
                 curvature: str = "surface_variation") -> FeatureMaps:
    """The six feature maps of a cloud (n, 3): the exact kNN from plan buckets, then the
    plane fits and the statistics, all in the buckets' cell order (neighbours lie close in
    memory), the maps put back in the cloud's order at the end."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    k = min(neighbours, len(points))
    if k < 3:
        raise ValueError(f"need at least 3 points for feature maps, got {len(points)}")
    if curvature not in ("surface_variation", "quadric"):
        raise ValueError(f"unknown curvature estimator {curvature!r}")
    buckets = PlanBuckets.of(points, k)
    d2, nbr = buckets.knn(k)
    pts = buckets.sorted_points
    n = len(pts)
    cov, normals, curv = np.empty((n, 6)), np.empty((n, 3)), np.empty(n)
    sv = curvature == "surface_variation"
    _plane_fits(pts, nbr, points.mean(axis=0), cov, normals, curv, sv)
    if not sv:
        eigvec = np.linalg.eigh(symmetric(cov))[1]
        normals = np.ascontiguousarray(eigvec[:, :, 0])
        _quadrics(pts, nbr, eigvec, curv)
    maps = np.empty((n, 6))
    _statistics(d2, nbr, normals, curv, maps)
    out = np.empty_like(maps)
    out[buckets.order] = maps
    return FeatureMaps(points=points, maps=out)
