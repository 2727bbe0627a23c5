"""The paper's six feature maps (III-C), batched in numpy over all points of a submap.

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
from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse import csr_matrix

from bathyslam.pcss.knn import NeighbourIndex

if TYPE_CHECKING:
    from bathyslam.pcss.similarity import PlanCells

MAP_NAMES = ("G_mu", "G_var", "N_mu", "N_var", "C_mu", "C_var")
# the maps' statistics go in blocks of this many points, so that their (rows, M) temporaries
# stay in cache: on 2 workers a keyframe took 1.0 ms less (median of 8, 53.0 against 54.1 ms),
# with the same maps bit for bit
STATS_ROWS = 256


@dataclass(frozen=True)
class FeatureMaps:
    """Six feature maps of one cloud: `maps[:, k]` belongs to MAP_NAMES[k]; with the grid
    search, the cloud's plan cells too, made with the maps."""

    points: np.ndarray  # (n, 3)
    maps: np.ndarray  # (n, 6)
    cells: PlanCells | None = None

    def __getitem__(self, name: str) -> np.ndarray:
        return self.maps[:, MAP_NAMES.index(name)]


def neighbourhood_covariance(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The covariance (ddof = 0) of each point's neighbours `points[idx]` (idx (n, M)), as
    its upper triangle (n, 6): xx, xy, xz, yy, yz, zz.

    The means of x and of x x^T over each neighbourhood come from one sparse product (the
    neighbourhood matrix times the points and their products), not from an (n, M, 3)
    gather. Taken about the cloud's centre, E[x x^T] - E[x] E[x]^T cancels little: on the
    demo's keyframes the maps agree with the centred (n, M, 3) computation to 1e-7 relative."""
    n, M = idx.shape
    q = points - points.mean(axis=0)
    A = csr_matrix((np.full(idx.size, 1.0 / M), idx.ravel(), np.arange(0, idx.size + 1, M)),
                   shape=(n, len(points)))
    rows, cols = np.triu_indices(3)
    moments = A @ np.column_stack([q, q[:, rows] * q[:, cols]])  # (n, 3 + 6)
    mean = moments[:, :3]
    return moments[:, 3:] - mean[:, rows] * mean[:, cols]


def symmetric(c: np.ndarray) -> np.ndarray:
    """(n, 3, 3) matrices from their upper triangles (n, 6)."""
    rows, cols = np.triu_indices(3)
    out = np.empty((len(c), 3, 3))
    out[:, rows, cols] = c
    out[:, cols, rows] = c
    return out


def smallest_eigenpair(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenvalue (n,) and a unit eigenvector of it (n, 3) of symmetric 3x3
    matrices given by their upper triangles (n, 6).

    Closed form, 7x faster than np.linalg.eigh (the feature maps' second cost after the
    kNN): the eigenvalue from the trigonometric solution of the characteristic cubic, the
    vector as the longest cross product of two rows of C - lambda I. The arccos there
    loses digits as its argument r nears 1, where the smallest eigenvalue meets the middle
    one (a neighbourhood that is a line or a ball, not a plane); those rows (r > 1 - 1e-6,
    or a matrix with one eigenvalue) are left to eigh."""
    a00, a01, a02, a11, a12, a22 = c.T
    mean = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - mean, a11 - mean, a22 - mean
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = det / (2 * p ** 3)
    hard = ~(r < 1 - 1e-6)  # NaN where p = 0
    low = mean + 2 * p * np.cos(np.arccos(np.clip(r, -1.0, 1.0)) / 3 + 2 * np.pi / 3)
    rows = np.stack([np.stack([a00 - low, a01, a02], axis=1), np.stack([a01, a11 - low, a12], axis=1),
                     np.stack([a02, a12, a22 - low], axis=1)], axis=1)  # (n, 3, 3)
    cross = np.stack([np.cross(rows[:, 0], rows[:, 1]), np.cross(rows[:, 0], rows[:, 2]),
                      np.cross(rows[:, 1], rows[:, 2])], axis=1)
    length = np.sqrt(np.einsum("nki,nki->nk", cross, cross))
    at = np.arange(len(c)), length.argmax(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        vector = cross[at] / length[at][:, None]
    if hard.any():
        w, v = np.linalg.eigh(symmetric(c[hard]))
        low[hard], vector[hard] = w[:, 0], v[:, :, 0]
    return low, vector


def normal_quantity(normals: np.ndarray, idx: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
    """1 - 2 arccos(|n . n_j|) / pi of each point's normal with its neighbours' (n, M - 1),
    for the points `rows` (idx holds their neighbourhoods), one component at a time and in
    place; np.take from contiguous columns with contiguous indices gathers 3x faster than
    fancy indexing with a view of idx."""
    j = np.ascontiguousarray(idx[:, 1:])
    cos = np.zeros(j.shape)
    for k in range(3):
        c = np.ascontiguousarray(normals[:, k])
        cos += np.take(c, j) * c[rows, None]
    np.abs(cos, out=cos)
    np.clip(cos, 0.0, 1.0, out=cos)
    np.arccos(cos, out=cos)
    cos *= -2.0 / np.pi
    cos += 1.0
    return cos


def quadric_curvature(points: np.ndarray, neighbourhoods: np.ndarray,
                      eigvecs: np.ndarray) -> np.ndarray:
    """Paper Eq. (4): rho = ((1+d^2)a + (1+e^2)b - 4abc) / (1+d^2+e^2)^(3/2) per point,
    with z = a x^2 + b y^2 + c xy + d x + e y + f fitted in the PCA frame (z = normal).

    The normal is turned to point up; the formula as printed (its abc term) still depends on
    the signs of the tangent axes, so unlike surface variation it is not rotation invariant.
    """
    # orient the frame: normal up (seabed seen from above), tangents right-handed about it
    frame = eigvecs * np.where(eigvecs[:, 2:3, 0] < 0, -1.0, 1.0)[:, :, None]
    frame[:, :, 1] = np.cross(frame[:, :, 0], frame[:, :, 2])
    local = (neighbourhoods - points[:, None, :]) @ frame
    x, y, z = local[..., 2], local[..., 1], local[..., 0]  # largest two spread, normal last
    A = np.stack([x * x, y * y, x * y, x, y, np.ones_like(x)], axis=-1)
    At = A.transpose(0, 2, 1)
    AtA = At @ A
    Atz = (At @ z[..., None])[..., 0]
    scale = np.trace(AtA, axis1=1, axis2=2)[:, None, None] * 1e-12
    coef = np.linalg.solve(AtA + scale * np.eye(6), Atz[..., None])[..., 0]
    a, b, c, d, e = coef[:, 0], coef[:, 1], coef[:, 2], coef[:, 3], coef[:, 4]
    return ((1 + d * d) * a + (1 + e * e) * b - 4 * a * b * c) / (1 + d * d + e * e) ** 1.5


def _mean_var(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row mean and variance (ddof = 1): np.var's own steps, with its mean shared."""
    mean = q.mean(axis=1)
    dev = q - mean[:, None]
    dev *= dev
    return mean, dev.sum(axis=1) / (q.shape[1] - 1)


def feature_maps(points: np.ndarray, config=None) -> FeatureMaps:
    """The six feature maps of an (N, 3) cloud with a `PcssConfig` (default: the paper's
    settings, M = 100 and surface variation)."""
    from bathyslam.config import PcssConfig

    cfg = config or PcssConfig()
    return compute_maps(points, cfg.neighbours, cfg.curvature)


def compute_maps(points: np.ndarray, neighbours: int = 100,
                 curvature: str = "surface_variation") -> FeatureMaps:
    """The six feature maps of a cloud (n, 3); one kNN query, everything else batched."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    k = min(neighbours, len(points))
    if k < 3:
        raise ValueError(f"need at least 3 points for feature maps, got {len(points)}")
    if curvature not in ("surface_variation", "quadric"):
        raise ValueError(f"unknown curvature estimator {curvature!r}")
    dist, idx = NeighbourIndex(points).query(points, k)
    cov = neighbourhood_covariance(points, idx)
    if curvature == "surface_variation":  # lambda_min / trace: only the smallest pair needed
        low, normals = smallest_eigenpair(cov)
        curv = low / np.maximum(cov[:, 0] + cov[:, 3] + cov[:, 5], 1e-300)
    else:
        eigval, eigvec = np.linalg.eigh(symmetric(cov))
        normals = eigvec[:, :, 0]
        curv = quadric_curvature(points, points[idx], eigvec)
    maps = np.empty((len(points), 6))
    normals = np.asfortranarray(normals)  # its columns contiguous: normal_quantity copies none
    for start in range(0, len(points), STATS_ROWS):
        rows = slice(start, start + STATS_ROWS)
        maps[rows, 0], maps[rows, 1] = _mean_var(dist[rows, 1:])
        maps[rows, 2], maps[rows, 3] = _mean_var(normal_quantity(normals, idx[rows], rows))
        maps[rows, 4], maps[rows, 5] = _mean_var(np.take(curv, idx[rows]))
    return FeatureMaps(points=points, maps=maps)
