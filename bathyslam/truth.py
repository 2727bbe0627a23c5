"""A survey's ground truth, kept apart from the survey: the simulator makes it, a truth file
(`dataset.truth`) or a bathyslam survey file carries it, and only the evaluator reads it. No
stage is given it, so no stage can lean on it (dead reckoning starts from the survey's own
first fix, or the origin)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bathyslam.survey import check_poses


@dataclass(frozen=True)
class Truth:
    """The true pose of every ping, in the survey's local frame."""

    poses: np.ndarray  # (P, 4, 4) T_world_vehicle

    def __post_init__(self) -> None:
        check_poses(self.poses, len(self.poses), "ground truth")

    def of(self, pings: np.ndarray) -> "Truth":
        """The truth of the pings at the indices `pings` (as `Survey.ping_subset`)."""
        return Truth(poses=self.poses[pings])

    def shifted(self, origin_m) -> "Truth":
        """The truth with its plan positions moved by -`origin_m`, into a survey's frame."""
        poses = self.poses.copy()
        poses[:, :2, 3] -= origin_m
        return Truth(poses=poses)
