"""North for the solved graph from the compass over the whole survey (DESIGN.md, Pose graph).

Loops and odometry fix the keyframes relative to each other, not the turn of the whole
survey about the vertical: the prior on keyframe 0 holds that to its dead-reckoned heading,
one compass reading, with that heading's compass deviation in it (a hard-iron offset makes
the error depend on the heading, e = a cos psi + b sin psi). Every keyframe's DR heading is
a compass reading too, so the solution's heading less the DR's, over the survey, is
c - a cos psi - b sin psi: fitted by least squares, c is how far the solution is turned
from the compass's north, the deviation averaged out by the headings the survey ran. Turning
the solution back by c about the vertical through keyframe 0 is a change of gauge: no
relative pose, depth or tilt moves, so no factor but keyframe 0's prior sees it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bathyslam.geometry import wrap_angle

MIN_SPREAD = 0.1  # cos and sin of the headings vary less than this (a spread of about 6 deg,
# one line): the deviation cannot be told from the turn, and c is the mean difference alone


@dataclass(frozen=True)
class NorthFit:
    """The turn taken out of the solution and the compass deviation fitted with it (rad)."""

    turn_rad: float  # c: the solution's heading less the compass's, before the turn
    deviation_rad: tuple[float, float]  # (a, b): DR heading error a cos psi + b sin psi


def fit_north(solved: np.ndarray, dr: np.ndarray) -> NorthFit:
    """c, a and b of wrap(yaw solved - yaw DR) = c - a cos psi - b sin psi over keyframe
    poses (K, 4, 4), psi the DR yaw; a and b are 0 along a direction the headings do not
    span (`MIN_SPREAD`), so that c takes what they would have explained."""
    psi = np.arctan2(dr[:, 1, 0], dr[:, 0, 0])
    diff = wrap_angle(np.arctan2(solved[:, 1, 0], solved[:, 0, 0]) - psi)
    X = np.column_stack([np.cos(psi), np.sin(psi)])
    mean_x = X.mean(axis=0)
    U, s, Vt = np.linalg.svd((X - mean_x) / np.sqrt(len(psi)), full_matrices=False)
    keep = s > MIN_SPREAD
    centred = (diff - diff.mean()) / np.sqrt(len(psi))
    coef = Vt[keep].T @ ((U[:, keep].T @ centred) / s[keep])  # -(a, b), min-norm
    turn = float(diff.mean() - mean_x @ coef)
    return NorthFit(turn_rad=turn, deviation_rad=(float(-coef[0]), float(-coef[1])))


def turned(poses: np.ndarray, turn_rad: float) -> np.ndarray:
    """Poses (K, 4, 4) turned by -turn_rad about the vertical through the first one's
    position."""
    c, s = np.cos(turn_rad), np.sin(turn_rad)
    M = np.eye(4)
    M[:2, :2] = [[c, s], [-s, c]]
    M[:3, 3] = poses[0, :3, 3] - M[:3, :3] @ poses[0, :3, 3]
    return M @ poses
