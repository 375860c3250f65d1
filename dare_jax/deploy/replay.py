"""``replay_bag``: run the onboard planner over a recorded bag and write its plans to a new bag.

Reads a ROS 2 bag (or ROS 1 ``.bag``) with ``rosbags``: every ``nav_msgs/OccupancyGrid`` on
the grid topic is planned on with the newest robot pose received before it (a
``PoseStamped``, ``PoseWithCovarianceStamped`` or ``Odometry`` topic), through the same
adapter a robot runs (``dare_jax.onboard.ros``), and the ``nav_msgs/Path`` is written to a
new ROS 2 bag at the grid's timestamp. A grid before any pose is skipped and counted.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from dare_jax.core.errors import DareError
from dare_jax.onboard.graph import OnboardError
from dare_jax.onboard.ros import RosPlanner, path_message

GRID_TYPE = "nav_msgs/msg/OccupancyGrid"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "nav_msgs/msg/Odometry", "geometry_msgs/msg/Pose")
PATH_TYPE = "nav_msgs/msg/Path"


def _pick(topics: dict[str, str], want: str | None, types: tuple[str, ...], what: str, flag: str) -> str:
    """The topic named ``want``, or the one topic of ``types`` in the bag."""
    if want is not None:
        if want not in topics:
            raise DareError(f"{flag} {want}: the bag has no such topic; it has "
                            f"{', '.join(f'{t} ({m})' for t, m in sorted(topics.items())) or 'none'}")
        if topics[want] not in types:
            raise DareError(f"{flag} {want}: its messages are {topics[want]}, not {' or '.join(types)}")
        return want
    found = sorted(t for t, m in topics.items() if m in types)
    if len(found) != 1:
        raise DareError(f"the bag has {len(found)} {what} topics ({', '.join(found) or 'none'}); name one with {flag}")
    return found[0]


def replay_bag(bag: Path, out: Path, weights: Path, *, grid_topic: str | None = None, pose_topic: str | None = None,
               path_topic: str = "/dare/path", seed: int = 0, progress: bool = True) -> dict:
    """Plan on every grid of ``bag``, write the paths to ``out`` (a new ROS 2 bag); returns a summary."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    from dare_jax.onboard.planner import OnboardPlanner, OnboardWeightsError

    bag, out = Path(bag), Path(out)
    if out.exists():
        raise DareError(f"{out} exists; the replay writes a new bag (choose another OUT or remove it)")
    try:
        planner = RosPlanner(OnboardPlanner.from_file(weights, seed=seed))
    except OnboardWeightsError as e:
        raise DareError(f"{weights}: {e}") from None
    if not bag.exists():
        raise DareError(f"{bag}: no such bag")
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    try:
        reader = AnyReader([bag], default_typestore=typestore)
        reader.open()
    except (AnyReaderError, OSError, ValueError) as e:
        raise DareError(f"{bag}: not a readable bag ({e})") from None
    stats = {"bag": str(bag), "out": str(out), "grids": 0, "paths": 0, "skipped_before_pose": 0, "done_at": None}
    times = []
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        grid_topic = _pick(topics, grid_topic, (GRID_TYPE,), "OccupancyGrid", "--grid-topic")
        pose_topic = _pick(topics, pose_topic, POSE_TYPES, "pose", "--pose-topic")
        conns = [c for c in reader.connections if c.topic in (grid_topic, pose_topic)]
        total = sum(c.msgcount for c in conns if c.topic == grid_topic)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total, desc="replay", unit="grid", dynamic_ncols=True)
        pose = None
        with Writer(out, version=9) as writer:
            conn_out = writer.add_connection(path_topic, PATH_TYPE, typestore=typestore)
            for conn, stamp, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == pose_topic:
                    pose = msg
                    continue
                stats["grids"] += 1
                if bar is not None:
                    bar.update(1)
                if pose is None:
                    stats["skipped_before_pose"] += 1
                    continue
                t0 = time.perf_counter()
                try:
                    path = planner.plan(msg, pose)
                except OnboardError as e:
                    raise DareError(f"{bag}: grid message {stats['grids']} on {grid_topic} (t = {stamp} ns): "
                                    f"{e}") from None
                times.append(1e3 * (time.perf_counter() - t0))
                writer.write(conn_out, stamp, typestore.serialize_cdr(path_message(path, typestore.types), PATH_TYPE))
                stats["paths"] += 1
                if path.done and stats["done_at"] is None:
                    stats["done_at"] = stats["grids"]
        if bar is not None:
            bar.close()
    except BaseException:
        import shutil

        shutil.rmtree(out, ignore_errors=True)  # no half-written bag
        raise
    finally:
        reader.close()
    stats.update(grid_topic=grid_topic, pose_topic=pose_topic, path_topic=path_topic,
                 ms_per_plan=float(np.mean(times)) if times else None)
    return stats
