"""ROS 2 messages in and out of the onboard planner (NumPy only, no ROS install needed).

::

    ros = RosPlanner(OnboardPlanner.from_file("weights.npz"))
    path = ros.plan(grid_msg, pose_msg)          # a PlannedPath: poses [N, 3] (x, y, yaw), map frame
    publisher.publish(path_message(path, TYPES))  # nav_msgs/Path

Messages are read by their fields, so the classes of ``rclpy`` (``nav_msgs.msg.OccupancyGrid``)
and the ones ``rosbags`` deserialises from a bag both work:

- the map: ``nav_msgs/OccupancyGrid``: ``data`` int8 row-major (``info.height`` rows of
  ``info.width`` cells, row 0 at the origin), ``info.resolution`` metres per cell,
  ``info.origin`` the pose of cell (0, 0)'s corner in the map frame. A yaw of the origin is
  honoured: the planner works in the grid's own axes and the path comes back rotated into
  the map frame. An origin tilted out of the xy plane (roll or pitch) is refused, and so is
  a yaw that changes within an episode (the node lattice would no longer line up);
- the robot: ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``, ``Pose`` or
  ``nav_msgs/Odometry``, in the grid's frame (a different ``header.frame_id`` is refused:
  transform the pose first);
- the output: a ``nav_msgs/Path``-shaped :class:`PlannedPath`, the robot's position and then
  the planned waypoints, each pose facing along its segment, stamped and framed as the map.
  :func:`path_message` turns it into a real message of whichever message classes it is
  given (``{"nav_msgs/msg/Path": Path, ...}`` from rclpy, or a rosbags typestore's
  ``types``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from dare_jax.onboard.graph import OnboardError

__all__ = ["GridInput", "PlannedPath", "RosPlanner", "path_message", "read_occupancy_grid", "read_pose",
           "yaw_quaternion", "MESSAGE_TYPES"]

# the message classes path_message() builds, by their ROS 2 names
MESSAGE_TYPES = ("builtin_interfaces/msg/Time", "std_msgs/msg/Header", "geometry_msgs/msg/Point",
                 "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Pose", "geometry_msgs/msg/PoseStamped",
                 "nav_msgs/msg/Path")
TILT_TOL = 1e-6  # |roll|, |pitch| (rad) above this is a tilted grid
YAW_TOL = 1e-6  # a yaw change (rad) above this within an episode is refused


@dataclasses.dataclass(frozen=True)
class GridInput:
    """An OccupancyGrid's content: ``grid`` int8[height, width], its frame and stamp."""

    grid: np.ndarray
    resolution: float
    origin: np.ndarray  # map-frame (x, y) of cell (0, 0)'s corner
    yaw: float  # rotation of the grid's axes in the map frame (rad)
    frame_id: str
    stamp: tuple[int, int]  # (sec, nanosec)


@dataclasses.dataclass(frozen=True)
class PlannedPath:
    """``poses`` float64[N, 3]: (x, y, yaw) in ``frame_id``, the robot first, then the waypoints."""

    poses: np.ndarray
    frame_id: str
    stamp: tuple[int, int]
    done: bool  # the graph had no utility left: exploration is complete


def _field(msg, path: str, what: str):
    obj = msg
    for name in path.split("."):
        if not hasattr(obj, name):
            raise OnboardError(f"{what} has no field {path!r} (got a {type(msg).__name__})")
        obj = getattr(obj, name)
    return obj


def _stamp(msg) -> tuple[int, int]:
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is None:
        return (0, 0)
    return int(getattr(stamp, "sec", 0)), int(getattr(stamp, "nanosec", 0))


def _frame(msg) -> str:
    return str(getattr(getattr(msg, "header", None), "frame_id", "") or "")


def _yaw_of(q, what: str) -> float:
    """Yaw of a quaternion (x, y, z, w); refuses a non-unit one and one with roll or pitch."""
    x, y, z, w = (float(getattr(q, k)) for k in "xyzw")
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise OnboardError(f"{what} orientation is not a unit quaternion (x, y, z, w) = ({x}, {y}, {z}, {w})")
    x, y, z, w = x / n, y / n, z / n, w / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    if abs(roll) > TILT_TOL or abs(pitch) > TILT_TOL:
        raise OnboardError(f"{what} is tilted out of the map's xy plane (roll {roll:.3g}, pitch {pitch:.3g} rad); "
                           "the planner needs a level 2-D grid")
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def read_occupancy_grid(msg) -> GridInput:
    """A ``nav_msgs/OccupancyGrid`` -> :class:`GridInput` (checks the sizes and the origin)."""
    w, h = int(_field(msg, "info.width", "OccupancyGrid")), int(_field(msg, "info.height", "OccupancyGrid"))
    res = float(_field(msg, "info.resolution", "OccupancyGrid"))
    data = np.asarray(_field(msg, "data", "OccupancyGrid")).reshape(-1)
    if data.dtype.kind not in "iu":
        raise OnboardError(f"OccupancyGrid data must be integers (int8 -1..100), got dtype {data.dtype}")
    if w < 1 or h < 1 or data.shape[0] != w * h:
        raise OnboardError(f"OccupancyGrid data has {data.shape[0]} values but info says {w} x {h} = {w * h} cells")
    pos = _field(msg, "info.origin.position", "OccupancyGrid")
    origin = np.array([float(pos.x), float(pos.y)], np.float64)
    if not np.isfinite(origin).all():
        raise OnboardError(f"OccupancyGrid origin is not finite: {tuple(origin.tolist())}")
    yaw = _yaw_of(_field(msg, "info.origin.orientation", "OccupancyGrid"), "OccupancyGrid origin")
    return GridInput(data.astype(np.int16).reshape(h, w), res, origin, yaw, _frame(msg), _stamp(msg))


def read_pose(msg) -> tuple[np.ndarray, float, str]:
    """The robot's (x, y), yaw and frame from a PoseStamped, PoseWithCovarianceStamped, Odometry or Pose."""
    pose = msg
    for _ in range(2):  # PoseStamped.pose, PoseWithCovariance(Stamped).pose.pose, Odometry.pose.pose
        if hasattr(pose, "position"):
            break
        pose = getattr(pose, "pose", None)
    if pose is None or not hasattr(pose, "position") or not hasattr(pose, "orientation"):
        raise OnboardError(f"the robot pose must be a PoseStamped, PoseWithCovarianceStamped, Odometry or Pose, "
                           f"got a {type(msg).__name__}")
    xy = np.array([float(pose.position.x), float(pose.position.y)], np.float64)
    if not np.isfinite(xy).all():
        raise OnboardError(f"the robot pose is not finite: {tuple(xy.tolist())}")
    return xy, _yaw_of(pose.orientation, "the robot pose"), _frame(msg)


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]], np.float64)


def _headings(points: np.ndarray, first: float) -> np.ndarray:
    """Yaw of each point: towards the next distinct point; the last (and a "stay") keep the one before."""
    yaw = np.empty(points.shape[0], np.float64)
    prev = first
    for i in range(points.shape[0]):
        ahead = points[i + 1:] - points[i]
        moving = np.flatnonzero(np.abs(ahead).max(-1) > 1e-9) if ahead.shape[0] else np.array([], int)
        if moving.shape[0]:
            d = ahead[moving[0]]
            prev = math.atan2(d[1], d[0])
        yaw[i] = prev
    return yaw


class RosPlanner:
    """An :class:`~dare_jax.onboard.planner.OnboardPlanner` fed and answered in ROS messages."""

    def __init__(self, planner):
        self.planner = planner
        self.yaw: float | None = None

    def reset(self) -> None:
        """A new episode (also forgets the grid's yaw)."""
        self.planner.reset()
        self.yaw = None

    @property
    def done(self) -> bool:
        return self.planner.done

    def plan(self, grid_msg, pose_msg) -> PlannedPath:
        g = read_occupancy_grid(grid_msg)
        xy, robot_yaw, pose_frame = read_pose(pose_msg)
        if pose_frame and g.frame_id and pose_frame != g.frame_id:
            raise OnboardError(f"the robot pose is in frame {pose_frame!r} but the grid in {g.frame_id!r}; "
                               "transform the pose into the grid's frame first")
        if self.yaw is not None and abs(math.remainder(g.yaw - self.yaw, 2 * math.pi)) > YAW_TOL:
            raise OnboardError(f"the grid's origin yaw changed from {self.yaw:.6f} to {g.yaw:.6f} rad within an "
                               "episode; call reset() to start a new one")
        self.yaw = g.yaw
        to_grid = _rot(-g.yaw)  # map frame -> the grid's axes (a rotation about the map origin)
        wps = self.planner.plan(g.grid, g.resolution, to_grid @ g.origin, to_grid @ xy)
        points = np.concatenate([xy[None], wps @ _rot(g.yaw).T])
        poses = np.concatenate([points, _headings(points, robot_yaw)[:, None]], axis=1)
        return PlannedPath(poses, g.frame_id, g.stamp, self.planner.done)


def _types(types, name: str):
    try:
        return types[name]
    except (KeyError, TypeError):
        raise OnboardError(f"path_message needs the message class {name!r} (give a mapping of "
                           f"{', '.join(MESSAGE_TYPES)})") from None


def path_message(path: PlannedPath, types):
    """``path`` as a ``nav_msgs/Path`` built from ``types`` (ROS 2 name -> message class)."""
    Time, Header, Point, Quaternion, Pose, PoseStamped, Path = (_types(types, n) for n in MESSAGE_TYPES)

    def header():
        return Header(stamp=Time(sec=int(path.stamp[0]), nanosec=int(path.stamp[1])), frame_id=path.frame_id)

    poses = []
    for x, y, yaw in path.poses.tolist():
        qx, qy, qz, qw = yaw_quaternion(yaw)
        poses.append(PoseStamped(header=header(), pose=Pose(position=Point(x=x, y=y, z=0.0),
                                                            orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))))
    return Path(header=header(), poses=poses)
