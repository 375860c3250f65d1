"""``export-onboard`` and ``onboard replay``: the onboard planner as a robot's bundle, and on a bag."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import tyro

from dare_jax.core.errors import DareError


def _weights(value: str) -> Path:
    """A weight file, or a shipped DARE file by name: ``dare-onboard`` (the one-step student,
    the onboard default) or ``dare`` (its 10-step teacher)."""
    path = Path(value)
    if path.is_file():
        return path
    if value in ("dare", "dare-onboard"):
        from dare_jax.core.shipped import shipped_weights

        return shipped_weights(value)
    raise DareError(f"{value}: no such weight file (give an exported .npz, or 'dare-onboard' / 'dare' for a "
                    f"shipped one)")


def export_onboard(weights: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="WEIGHTS")]],
                   out: Path = Path("dare_onboard"), seed: int = 0, force: bool = False) -> None:
    """Write the NumPy-only onboard planner of WEIGHTS as a folder a robot installs (``--out DIR``).

    DIR holds the planner as a small package (``dare_onboard``: NumPy only, Python >= 3.10)
    with the weights and their card, a README, ``example.py`` on an example grid, a
    ``pyproject.toml`` for ``pip install DIR`` and ``ros2_node.py``, an rclpy node on the
    tested ROS adapter. The weights are planned with once before anything is written.

    Args:
        weights: an exported DARE weight file (``export``), or ``dare-onboard`` (the shipped one-step
            student) or ``dare`` (its 10-step teacher).
        out: the folder to write (refused when it exists and is not empty, unless --force).
        seed: the sampling seed of the check plan and the example grid's layout.
        force: replace a non-empty OUT.
    """
    from dare_jax.deploy.bundle import export_onboard as run

    print(json.dumps(run(_weights(weights), out, seed=seed, force=force)))


def replay(bag: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="BAG")]],
           out: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="OUT")]], weights: str = "dare-onboard",
           grid_topic: str | None = None, pose_topic: str | None = None, path_topic: str = "/dare/path",
           seed: int = 0) -> None:
    """Replay a bag through the onboard planner: its OccupancyGrid + pose messages in, a new bag of Paths out.

    Each ``nav_msgs/OccupancyGrid`` is planned on with the newest robot pose before it, as a
    robot would, and the ``nav_msgs/Path`` (the robot, then the waypoints) is written to OUT
    at the grid's timestamp. Prints a JSON summary (grids, paths, ms per plan).

    Args:
        bag: the ROS 2 bag folder (or ROS 1 .bag) to read.
        out: the ROS 2 bag to write (must not exist).
        weights: an exported DARE weight file, or ``dare-onboard`` (the shipped one-step student,
            the default) or ``dare`` (its 10-step teacher).
        grid_topic: the OccupancyGrid topic (unset: the bag's only one).
        pose_topic: the robot pose topic: PoseStamped, PoseWithCovarianceStamped or Odometry
            (unset: the bag's only one).
        path_topic: the topic of the written Path messages.
        seed: the planner's sampling seed.
    """
    from dare_jax.deploy.replay import replay_bag

    stats = replay_bag(bag, out, _weights(weights), grid_topic=grid_topic, pose_topic=pose_topic,
                       path_topic=path_topic, seed=seed, progress=sys.stderr.isatty())
    print(json.dumps(stats))
