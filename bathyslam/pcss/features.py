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

import numpy as np
from scipy.sparse import csr_matrix

from bathyslam.pcss.knn import NeighbourIndex

MAP_NAMES = ("G_mu", "G_var", "N_mu", "N_var", "C_mu", "C_var")


@dataclass(frozen=True)
class FeatureMaps:
    """Six feature maps of one cloud: `maps[:, k]` belongs to MAP_NAMES[k]."""

    points: np.ndarray  # (n, 3)
    maps: np.ndarray  # (n, 6)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.maps[:, MAP_NAMES.index(name)]


def neighbourhood_pca(points: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (n, 3) ascending and eigenvectors (n, 3, 3) (columns) of the covariance
    (ddof = 0) of each point's neighbours `points[idx]` (idx (n, M)).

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
    cov = np.empty((n, 3, 3))
    cov[:, rows, cols] = moments[:, 3:] - mean[:, rows] * mean[:, cols]
    cov[:, cols, rows] = cov[:, rows, cols]
    return np.linalg.eigh(cov)


def normal_quantity(normals: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """1 - 2 arccos(|n . n_j|) / pi of each point's normal with its neighbours' (n, M - 1),
    one component at a time (gathers of contiguous columns) and in place."""
    j = idx[:, 1:]
    cos = np.zeros(j.shape)
    for k in range(3):
        c = np.ascontiguousarray(normals[:, k])
        cos += c[j] * c[:, None]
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
    return q.mean(axis=1), q.var(axis=1, ddof=1)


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
    dist, idx = NeighbourIndex(points).query(points, k)
    eigval, eigvec = neighbourhood_pca(points, idx)
    normals = eigvec[:, :, 0]
    if curvature == "surface_variation":
        curv = eigval[:, 0] / np.maximum(eigval.sum(axis=1), 1e-300)
    elif curvature == "quadric":
        curv = quadric_curvature(points, points[idx], eigvec)
    else:
        raise ValueError(f"unknown curvature estimator {curvature!r}")
    maps = np.column_stack([*_mean_var(dist[:, 1:]), *_mean_var(normal_quantity(normals, idx)),
                            *_mean_var(curv[idx])])
    return FeatureMaps(points=points, maps=maps)
