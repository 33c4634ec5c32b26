"""Camera trajectories in the TUM text format, as written by a host SLAM system.

One pose per line: ``timestamp tx ty tz qx qy qz qw`` (seconds; metres; a unit quaternion, x y z
w). Each pose is ``T_world_cam``: the camera-to-world transform of the camera (optical frame, x
right, y down, z forward) in the file's own world frame. Blank lines and lines starting with
``#`` are skipped. ``gom_graph.io.outputs`` writes the same format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gom_graph.data.tum import nearest_within, tum_pose_to_matrix
from gom_graph.errors import InputError


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Timestamps (sorted) and 4 x 4 ``T_world_cam`` poses of a TUM trajectory file; an
    InputError naming the line for a malformed one."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"trajectory file {path} does not exist")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read trajectory file {path}: {err}") from None
    stamps, poses = [], []
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 8:
            raise InputError(f"{path}:{number}: expected 8 columns 'timestamp tx ty tz qx qy qz "
                             f"qw', got {len(fields)}")
        try:
            stamp = float(fields[0])
            pose = tum_pose_to_matrix(fields[1:8])
        except InputError as err:  # (an InputError is also a ValueError: caught first)
            raise InputError(f"{path}:{number}: {err}") from None
        except ValueError:
            raise InputError(f"{path}:{number}: not a number in '{line.strip()}'") from None
        if not np.isfinite(stamp):
            raise InputError(f"{path}:{number}: the timestamp is not finite")
        stamps.append(stamp)
        poses.append(pose)
    if not poses:
        raise InputError(f"trajectory file {path} has no poses")
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps)[order], [poses[i] for i in order]


class TimedPoses:
    """Poses looked up by timestamp: the nearest one within ``max_time_diff`` seconds."""

    def __init__(self, path: Path, max_time_diff: float) -> None:
        if not max_time_diff >= 0:
            raise InputError(f"max_time_diff must be >= 0 s, got {max_time_diff}")
        self.path = Path(path)
        self.stamps, self.poses = read_tum_trajectory(self.path)
        self.max_time_diff = float(max_time_diff)

    def at(self, timestamp: float, what: str) -> np.ndarray:
        """The pose nearest to ``timestamp``; InputError naming ``what`` when none is close."""
        i = nearest_within(self.stamps, float(timestamp), self.max_time_diff)
        if i is None:
            nearest = self.stamps[int(np.argmin(np.abs(self.stamps - timestamp)))]
            raise InputError(f"{what} (timestamp {timestamp:.6f}) has no pose in {self.path} "
                             f"within {self.max_time_diff:g} s (nearest {nearest:.6f}); "
                             "raise odometry.trajectory.max_time_diff or check the timestamps")
        return self.poses[i]
