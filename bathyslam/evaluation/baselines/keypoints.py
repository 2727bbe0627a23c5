"""A keypoint baseline after Hammond et al. (2015): each crop gridded to a depth image, SIFT
keypoints (OpenCV) matched with Lowe's ratio test, a RANSAC similarity transform between the
images; score = its number of inliers."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import distance_transform_edt

from bathyslam.extras import require

IMAGE_CELLS = 64  # depth image side over the crop: 2d / 64 per cell, ~2 of 8192 points per cell
RATIO = 0.8
RANSAC_PX = 3.0


def depth_image(points: np.ndarray, centre: np.ndarray, half_size_m: float) -> np.ndarray:
    """uint8 image of the crop's mean depth per cell (detrended by a plane, 1-99 % stretched;
    an empty cell takes its nearest filled cell's value, so holes make no edges)."""
    cell = 2 * half_size_m / IMAGE_CELLS
    ij = np.floor((points[:, :2] - centre[:2] + half_size_m) / cell).astype(np.int64)
    ok = np.all((ij >= 0) & (ij < IMAGE_CELLS), axis=1)
    A = np.column_stack([points[ok, :2] - centre[:2], np.ones(ok.sum())])
    plane, *_ = np.linalg.lstsq(A, points[ok, 2], rcond=None)
    z = points[ok, 2] - A @ plane
    flat = ij[ok, 0] * IMAGE_CELLS + ij[ok, 1]
    n = np.bincount(flat, minlength=IMAGE_CELLS**2)
    s = np.bincount(flat, weights=z, minlength=IMAGE_CELLS**2)
    img = (s / np.maximum(n, 1)).reshape(IMAGE_CELLS, IMAGE_CELLS)
    empty = (n == 0).reshape(IMAGE_CELLS, IMAGE_CELLS)
    if empty.all():
        return np.zeros((IMAGE_CELLS, IMAGE_CELLS), np.uint8)
    _, (ii, jj) = distance_transform_edt(empty, return_indices=True)
    img = img[ii, jj]
    lo, hi = np.percentile(img, [1, 99])
    u = np.clip((img - lo) / max(hi - lo, 1e-9), 0, 1)
    return (u * 255).astype(np.uint8)


class SiftKeypoints:
    """Baseline interface: keyframe crops in, one score (RANSAC inliers) per pair out."""

    name = "SIFT keypoints (Hammond 2015)"
    requires = "cv2"

    def __init__(self, half_size_m: float) -> None:
        self.half_size_m = half_size_m

    def score_pairs(self, keyframes: list, pairs: np.ndarray) -> np.ndarray:
        cv2 = require(self.requires, f"the {self.name} baseline")
        sift = cv2.SIFT_create()
        feats = {}
        for k in np.unique(pairs):
            img = depth_image(keyframes[k].points, keyframes[k].position, self.half_size_m)
            feats[int(k)] = sift.detectAndCompute(img, None)
        matcher = cv2.BFMatcher(cv2.NORM_L2)
        return np.array([self._inliers(matcher, feats[int(i)], feats[int(j)]) for i, j in pairs],
                        dtype=float)

    @staticmethod
    def _inliers(matcher, a, b) -> int:
        import cv2  # loaded by score_pairs

        (kp_a, des_a), (kp_b, des_b) = a, b
        if des_a is None or des_b is None or len(kp_a) < 2 or len(kp_b) < 2:
            return 0
        good = [m[0] for m in matcher.knnMatch(des_a, des_b, k=2)
                if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
        if len(good) < 3:
            return 0
        src = np.float32([kp_a[m.queryIdx].pt for m in good])
        dst = np.float32([kp_b[m.trainIdx].pt for m in good])
        cv2.setRNGSeed(0)
        _, mask = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC,
                                              ransacReprojThreshold=RANSAC_PX)
        return int(mask.sum()) if mask is not None else 0
