"""What the survey measures absolutely, as pose-graph factors: each keyframe's depth (and tilt),
where it started, and position fixes (surface GNSS, USBL).

The depth factor: the pressure sensor measures depth absolutely; with relative factors only,
loops walked the Antarctica-sized survey's keyframes 24 m off in depth, and 1 deg in tilt, by
its end. The start: the first keyframe's DR pose with the survey's own sigmas (the start fix's
position, the heading's at the start; without heading states a tight prior holds the gauge).
A fix is a `GPSFactorArm` on the keyframe nearest it in time, its lever arm the DR track from
that keyframe to the fix's time (body frame), its sigma the fix's grown by DR's over that
stretch, under a robust kernel: USBL has outliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FREE_M = 1e6  # sigma of an axis a factor leaves unconstrained (m)


@dataclass(frozen=True)
class Absolute:
    """How well dead reckoning knows what it measures absolutely at every keyframe: the
    tilt (roll and pitch, from gravity; rad) and the depth (m). None: no factor for it."""

    tilt_rad: float | None
    depth_m: float | None

    def factors(self, k: int, dr_pose: np.ndarray) -> list:
        """Keyframe k's factors at its DR pose: the body-frame direction of up (yaw-free)
        and the world z."""
        import gtsam
        from gtsam.symbol_shorthand import X

        out = []
        if self.tilt_rad is not None:
            up = np.array([0.0, 0.0, 1.0])
            out.append(gtsam.AttitudeFactorPose3(
                X(k), gtsam.Unit3(up), gtsam.noiseModel.Isotropic.Sigma(2, self.tilt_rad),
                gtsam.Unit3(np.asarray(dr_pose[:3, :3], dtype=float).T @ up)))
        if self.depth_m is not None:
            sigmas = np.array([FREE_M, FREE_M, self.depth_m])  # x, y unconstrained
            out.append(gtsam.PoseTranslationPrior3D(
                X(k), np.asarray(dr_pose[:3, 3], dtype=float),
                gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        return out


NO_ABSOLUTE = Absolute(tilt_rad=None, depth_m=None)


@dataclass(frozen=True)
class StartPrior:
    """Sigmas of the prior on keyframe 0 at its DR pose: tilt and heading (rad) and position
    (m, per axis)."""

    tilt_rad: float
    yaw_rad: float
    position_m: float

    def factor(self, pose: np.ndarray, *, free_yaw: bool = False, free_position: bool = False):
        """The prior; `free_yaw`: its heading left to the heading states (`heading`);
        `free_position`: its position left to fixes."""
        import gtsam
        from gtsam.symbol_shorthand import X

        from bathyslam.graph import clean_pose

        yaw = 1.0 if free_yaw else self.yaw_rad  # 1 rad: free next to any heading factor
        position = FREE_M if free_position else self.position_m
        sig = np.array([self.tilt_rad, self.tilt_rad, yaw] + [position] * 3)
        return gtsam.PriorFactorPose3(X(0), clean_pose(pose), gtsam.noiseModel.Diagonal.Sigmas(sig))


@dataclass(frozen=True)
class Fix:
    """A horizontal position fix as a factor on keyframe `k`."""

    k: int
    t_s: float
    xy_m: np.ndarray  # (2,) local frame
    lever_m: np.ndarray  # (3,) the DR position at t_s in keyframe k's DR body frame
    sigma_m: float  # the fix's stated sigma grown by DR's over the lever

    def factor(self, kernel_width: float | None):
        """gtsam's GPSFactorArm (z free), under a Cauchy kernel of `kernel_width` (whitened
        units; None: Gaussian)."""
        import gtsam
        from gtsam.symbol_shorthand import X

        base = gtsam.noiseModel.Diagonal.Sigmas(np.array([self.sigma_m, self.sigma_m, FREE_M]))
        noise = base if kernel_width is None else gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(kernel_width), base)
        return gtsam.GPSFactorArm(X(self.k), np.r_[self.xy_m, 0.0], self.lever_m, noise)

    def residual_m(self, pose: np.ndarray) -> float:
        """Horizontal distance of the fix from where `pose` (keyframe k's) puts it."""
        return float(np.linalg.norm((pose[:3, :3] @ self.lever_m + pose[:3, 3])[:2] - self.xy_m))


def keyframe_fixes(fixes, dr_poses: np.ndarray, ping_time_s: np.ndarray, pings: np.ndarray,
                   relative_sigma) -> tuple[Fix, ...]:
    """Each fix (`survey.FixData`, or None) on the keyframe nearest it in time.
    `relative_sigma(a, b)` is DR's horizontal sigma of ping b relative to ping a."""
    if fixes is None or not len(pings):
        return ()
    t_kf = ping_time_s[pings]
    out = []
    for t, xy, sigma in zip(fixes.t_s, fixes.xy_m, fixes.sigma_m):
        k = int(np.argmin(np.abs(t_kf - t)))
        p = int(np.clip(np.searchsorted(ping_time_s, t), 1, len(ping_time_s) - 1))
        w = (t - ping_time_s[p - 1]) / max(ping_time_s[p] - ping_time_s[p - 1], 1e-9)
        w = float(np.clip(w, 0.0, 1.0))
        at = (1 - w) * dr_poses[p - 1, :3, 3] + w * dr_poses[p, :3, 3]
        near = p - 1 if w < 0.5 else p
        lo, hi = sorted((int(pings[k]), near))
        grown = float(relative_sigma(np.array([lo]), hi)[0]) / np.sqrt(2)  # per axis
        lever = dr_poses[pings[k], :3, :3].T @ (at - dr_poses[pings[k], :3, 3])
        out.append(Fix(k=k, t_s=float(t), xy_m=np.asarray(xy, dtype=float), lever_m=lever,
                       sigma_m=float(np.hypot(sigma, grown))))
    return tuple(out)
