"""``export_onboard``: the onboard planner as a folder a robot installs with NumPy alone.

::

    OUT/
      README.md            what it is, install, use, the ROS 2 node, what is tested
      pyproject.toml       ``pip install OUT`` (package ``dare-onboard``, numpy only, Python >= 3.10)
      dare_onboard/        the planner: dare_jax.onboard and the NumPy-only base it imports,
                           with imports made relative; weights.npz (+ weights.md, the model card)
      example.py           plans on example_grid.npz, once as arrays and once as ROS-shaped messages
      example_grid.npz     a partly seen grid (int8 OccupancyGrid values), its resolution, origin, pose
      ros2_node.py         a thin rclpy node on the same adapter (runs where ROS 2 is installed)

The modules copied are found by following the imports of ``dare_jax.onboard`` (an import
of anything but ``dare_jax.core`` and ``dare_jax.onboard`` is refused), so the bundle is the
tested code itself, not a second copy to keep in step.
"""

from __future__ import annotations

import ast
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

from dare_jax import __version__
from dare_jax.core.cells import FREE, OCCUPIED, UNKNOWN
from dare_jax.core.errors import DareError
from dare_jax.core.lines import ray_table
from dare_jax.core.weights import WeightsError, read_weights

PACKAGE = "dare_onboard"
ROOT = Path(__file__).resolve().parents[1]  # the dare_jax package
ENTRY = ("planner", "ros")  # the onboard modules the bundle exposes (their imports come along)
MIN_PYTHON = (3, 10)
_IMPORT = re.compile(r"^(\s*)from dare_jax\.(core|onboard)\.(\w+) import ", re.M)


def _imports(text: str, name: str) -> list[str]:
    """The ``dare_jax`` modules a source imports (dotted names), parsed with the bundle's
    oldest Python's grammar."""
    out = []
    for node in ast.walk(ast.parse(text, name, feature_version=MIN_PYTHON)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "dare_jax":
            out.append(node.module)
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names if a.name.split(".")[0] == "dare_jax"]
    return out


def module_closure() -> dict[str, Path]:
    """Bundle module name -> source file: ``dare_jax.onboard``'s entry modules and all they import."""
    todo, files = [f"dare_jax.onboard.{m}" for m in ENTRY], {}
    while todo:
        name = todo.pop()
        parts = name.split(".")
        if len(parts) != 3 or parts[1] not in ("core", "onboard"):
            raise DareError(f"the onboard planner imports {name}, which is not part of the NumPy-only bundle")
        if parts[2] in files:
            if files[parts[2]] != ROOT / parts[1] / f"{parts[2]}.py":
                raise DareError(f"two modules named {parts[2]!r} (core and onboard) cannot share the bundle")
            continue
        path = ROOT / parts[1] / f"{parts[2]}.py"
        files[parts[2]] = path
        todo += _imports(path.read_text(), str(path))
    return files


def bundle_source(path: Path) -> str:
    """A module's source with its ``dare_jax.core`` / ``dare_jax.onboard`` imports made relative."""
    text = _IMPORT.sub(lambda m: f"{m.group(1)}from .{m.group(3)} import ", path.read_text())
    left = _imports(text, str(path))
    if left:
        raise DareError(f"{path.name}: imports {', '.join(left)} that the bundle cannot make relative")
    return text


# ---- the example grid -------------------------------------------------------------------------

def example_world(seed: int, shape=(80, 110)) -> tuple[np.ndarray, tuple[int, int]]:
    """A small office of rooms off a corridor (bool free[h, w]) and a start cell (x, y)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    free = np.zeros(shape, bool)
    free[2:-2, 2:-2] = True
    mid = h // 2
    free[mid - 4, 2:-2] = free[mid + 4, 2:-2] = False  # the corridor's walls
    for x in range(2 + int(rng.integers(14, 20)), w - 6, int(rng.integers(16, 22))):
        free[2:mid - 4, x] = free[mid + 5:-2, x] = False  # room walls
    for x in range(4, w - 6, 6):  # doors into the rooms, some closed
        for y in (mid - 4, mid + 4):
            if rng.random() < 0.35:
                free[y, x:x + 3] = True
    for _ in range(10):  # furniture
        y, x = int(rng.integers(4, h - 8)), int(rng.integers(4, w - 8))
        if abs(y - mid) > 6:
            free[y:y + int(rng.integers(2, 5)), x:x + int(rng.integers(2, 5))] = False
    return free, (8, mid)


def scan(free: np.ndarray, cell: tuple[int, int], radius_cells: int, n_rays: int) -> np.ndarray:
    """What a lidar at ``cell`` sees: belief int8 (-1 unknown, 0 free, 1 occupied); each ray
    reveals its cells up to and including the first occupied one."""
    off, valid = ray_table(n_rays, radius_cells)
    h, w = free.shape
    xs, ys = off[..., 0] + cell[0], off[..., 1] + cell[1]
    valid = valid & (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    xs, ys = np.clip(xs, 0, w - 1), np.clip(ys, 0, h - 1)
    hit = valid & ~free[ys, xs]
    before = np.cumsum(hit, axis=1) - hit  # occupied cells passed before this one
    seen = valid & (before == 0)
    belief = np.full(free.shape, UNKNOWN, np.int8)
    belief[ys[seen], xs[seen]] = np.where(free[ys[seen], xs[seen]], FREE, OCCUPIED)
    return belief


def example_grid(graph: dict, seed: int) -> dict[str, np.ndarray]:
    """The example input: a first lidar scan of ``example_world`` at the weights' resolution."""
    free, start = example_world(seed)
    res = float(graph.get("cell_size", 0.4))
    radius = int(round(float(graph.get("sensor_range", 20.0)) / res / 2))  # half range: an unfinished picture
    belief = scan(free, start, radius, int(graph.get("n_rays", 720)))
    grid = np.where(belief == OCCUPIED, 100, belief).astype(np.int8)  # OccupancyGrid values
    origin = np.array([-2.0, -5.0])
    robot = origin + (np.asarray(start, np.float64) + 0.5) * res
    return {"grid": grid, "resolution": np.float64(res), "origin": origin, "robot_xy": robot}


# ---- the folder -------------------------------------------------------------------------------

def export_onboard(weights: Path, out: Path, seed: int = 0, force: bool = False) -> dict:
    """Write the bundle of ``weights`` (an exported DARE ``.npz``) to ``out``; returns a summary."""
    weights = Path(weights)
    try:
        arrays, manifest = read_weights(weights)
    except WeightsError as e:
        raise DareError(str(e)) from None
    from dare_jax.onboard.planner import OnboardError, OnboardPlanner

    example = example_grid(manifest.get("graph", {}), seed)
    try:  # the weights must be ones the planner runs: plan once on the example before writing anything
        planner = OnboardPlanner(arrays, manifest, seed=seed)
        first = planner.plan(example["grid"], float(example["resolution"]), example["origin"], example["robot_xy"])
    except OnboardError as e:
        raise DareError(f"{weights}: the onboard planner cannot run these weights: {e}") from None
    out = Path(out)
    if out.exists() and not out.is_dir():  # --force replaces a bundle folder, never a file
        raise DareError(f"--out {out} is a file, not a folder for the bundle")
    if out.exists() and any(out.iterdir()) and not force:
        raise DareError(f"{out} exists and is not empty; choose a new --out or pass --force")
    files = module_closure()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".export-onboard-", dir=out.parent))
    try:
        pkg = tmp / PACKAGE
        pkg.mkdir()
        for name, path in sorted(files.items()):
            (pkg / f"{name}.py").write_text(bundle_source(path))
        (pkg / "__init__.py").write_text(_INIT.format(version=__version__))
        shutil.copyfile(weights, pkg / "weights.npz")
        card = weights.with_suffix(".md")
        if card.is_file():
            shutil.copyfile(card, pkg / "weights.md")
        np.savez(tmp / "example_grid.npz", **example)
        (tmp / "example.py").write_text(_EXAMPLE)
        (tmp / "ros2_node.py").write_text(_NODE)
        (tmp / "pyproject.toml").write_text(_PYPROJECT.format(version=__version__, py=".".join(map(str, MIN_PYTHON))))
        model = manifest.get("model", {})
        (tmp / "README.md").write_text(_README.format(
            version=__version__, weights=weights.name, preset=manifest.get("meta", {}).get("preset") or "?",
            params=f"{sum(int(np.prod(a.shape)) for a in arrays.values()):,}", d=model.get("embed_dim", "?"),
            py=".".join(map(str, MIN_PYTHON)), modules=", ".join(sorted(files)),
            card="`dare_onboard/weights.md`" if card.is_file() else "not shipped with these weights"))
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"out": str(out), "package": PACKAGE, "modules": sorted(files), "weights": str(weights),
            "python": f">={'.'.join(map(str, MIN_PYTHON))}", "example_first_waypoint": first[0].tolist(),
            "bytes": sum(p.stat().st_size for p in out.rglob("*") if p.is_file())}


_INIT = '''"""dare-onboard: the DARE exploration planner (NumPy only), exported from dare-jax {version}.

    from dare_onboard import load
    planner = load(seed=0)                       # the bundled weights
    waypoints = planner.plan(grid, resolution, origin, robot_xy)

``RosPlanner`` / ``path_message`` take and give ROS 2 messages (see README.md).
"""

from pathlib import Path

from .graph import OnboardError
from .planner import OnboardPlanner, OnboardWeightsError, occupancy_to_belief
from .ros import GridInput, PlannedPath, RosPlanner, path_message, read_occupancy_grid, read_pose

__version__ = "{version}"
WEIGHTS = Path(__file__).resolve().parent / "weights.npz"

__all__ = ["OnboardError", "OnboardPlanner", "OnboardWeightsError", "occupancy_to_belief", "GridInput",
           "PlannedPath", "RosPlanner", "path_message", "read_occupancy_grid", "read_pose", "WEIGHTS", "load"]


def load(weights=None, **settings) -> OnboardPlanner:
    """An OnboardPlanner of ``weights`` (default: the bundled file); settings as OnboardPlanner."""
    return OnboardPlanner.from_file(WEIGHTS if weights is None else weights, **settings)
'''

_EXAMPLE = '''"""Plan on the example grid: as arrays, then as ROS 2-shaped messages (no ROS needed).

    python example.py
"""

import math
from pathlib import Path
from types import SimpleNamespace as Msg

import numpy as np

from dare_onboard import RosPlanner, load

HERE = Path(__file__).resolve().parent
ex = np.load(HERE / "example_grid.npz")
grid, res, origin, robot = ex["grid"], float(ex["resolution"]), ex["origin"], ex["robot_xy"]

planner = load(seed=0)
waypoints = planner.plan(grid, res, origin, robot)
t = planner.last["timings_ms"]
print(f"grid {grid.shape[1]} x {grid.shape[0]} cells at {res} m, robot at ({robot[0]:.2f}, {robot[1]:.2f}) m")
print("waypoints (m, map frame):", np.round(waypoints, 2).tolist())
print(f"one plan: {t['total']:.1f} ms (graph {t['graph']:.1f}, encoder {t['encoder']:.1f}, "
      f"sampler {t['sampler']:.1f})")

# The same input as a nav_msgs/OccupancyGrid and a geometry_msgs/PoseStamped would carry it:
# rclpy's messages and rosbags' have exactly these fields.
def quaternion(yaw):
    return Msg(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

header = Msg(stamp=Msg(sec=1, nanosec=0), frame_id="map")
grid_msg = Msg(header=header, data=grid.reshape(-1),
               info=Msg(resolution=res, width=grid.shape[1], height=grid.shape[0],
                        origin=Msg(position=Msg(x=float(origin[0]), y=float(origin[1]), z=0.0),
                                   orientation=quaternion(0.0))))
pose_msg = Msg(header=header, pose=Msg(position=Msg(x=float(robot[0]), y=float(robot[1]), z=0.0),
                                       orientation=quaternion(0.0)))
path = RosPlanner(load(seed=0)).plan(grid_msg, pose_msg)
print("path poses (x, y, yaw):", np.round(path.poses, 2).tolist())
assert np.allclose(path.poses[1:, :2], waypoints)
print("ok")
'''

_NODE = '''"""A ROS 2 node around the DARE onboard planner: OccupancyGrid + pose in, nav_msgs/Path out.

Runs where ROS 2 (rclpy, nav_msgs, geometry_msgs) is installed, e.g. Humble on Ubuntu 22.04:

    pip install .                        # this folder: numpy and the planner
    source /opt/ros/humble/setup.bash
    python ros2_node.py --ros-args -r map:=/map -r pose:=/robot_pose -p seed:=0

Subscribes ``map`` (nav_msgs/OccupancyGrid, latched) and ``pose`` (geometry_msgs/PoseStamped in
the map's frame); on each map it plans and publishes ``dare/path`` (nav_msgs/Path: the robot,
then the waypoints; drive to the second pose). The adapter it calls (``dare_onboard.ros``) is
tested in dare-jax's CI on recorded bags; this rclpy shell is not.
"""

import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from nav_msgs.msg import OccupancyGrid, Path
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from std_msgs.msg import Header

from dare_onboard import WEIGHTS, OnboardError, RosPlanner, load, path_message

TYPES = {"builtin_interfaces/msg/Time": Time, "std_msgs/msg/Header": Header, "geometry_msgs/msg/Point": Point,
         "geometry_msgs/msg/Quaternion": Quaternion, "geometry_msgs/msg/Pose": Pose,
         "geometry_msgs/msg/PoseStamped": PoseStamped, "nav_msgs/msg/Path": Path}


class DarePlannerNode(Node):
    def __init__(self):
        super().__init__("dare_planner")
        weights = self.declare_parameter("weights", str(WEIGHTS)).value
        seed = self.declare_parameter("seed", 0).value
        self.ros = RosPlanner(load(weights, seed=seed))
        self.pose = None
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(PoseStamped, "pose", self.on_pose, 10)
        self.create_subscription(OccupancyGrid, "map", self.on_map, latched)
        self.publisher = self.create_publisher(Path, "dare/path", 1)

    def on_pose(self, msg):
        self.pose = msg

    def on_map(self, msg):
        if self.pose is None:
            self.get_logger().warn("a map but no pose yet; waiting for the pose")
            return
        try:
            path = self.ros.plan(msg, self.pose)
        except OnboardError as e:
            self.get_logger().error(str(e))
            return
        self.publisher.publish(path_message(path, TYPES))
        if path.done:
            self.get_logger().info("exploration complete: no frontier with utility left")


def main():
    rclpy.init()
    node = DarePlannerNode()
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
'''

_PYPROJECT = '''[build-system]
requires = ["setuptools>=64"]
build-backend = "setuptools.build_meta"

[project]
name = "dare-onboard"
version = "{version}"
description = "The DARE exploration planner (NumPy only), exported from dare-jax"
requires-python = ">={py}"
dependencies = ["numpy>=2.0"]

[tool.setuptools]
packages = ["dare_onboard"]

[tool.setuptools.package-data]
dare_onboard = ["weights.npz", "weights.md"]
'''

_README = '''# dare-onboard

The DARE exploration planner for a robot's own computer: an occupancy grid and the robot's
pose in, the next waypoints out. NumPy is its only dependency; it runs on Python {py} or
newer (ROS 2 Humble's 3.10 included). Exported by dare-jax {version} from `{weights}`
(preset `{preset}`, {params} parameters, width {d}); model card: {card}.

## Install and try

    python -m venv venv && venv/bin/pip install .     # or: put this folder on PYTHONPATH
    venv/bin/python example.py

`example.py` plans on `example_grid.npz` (a first lidar scan of a small office), once with
arrays and once through the ROS adapter with message-shaped objects, and prints the
waypoints and the time of one plan.

## Use

    from dare_onboard import load
    planner = load(seed=0)                 # dare_onboard/weights.npz; load("other.npz") for another file
    planner.reset()                        # a new episode: the next pose anchors the node lattice
    waypoints = planner.plan(grid, resolution, origin, robot_xy)   # [7, 2] metres, map frame
    drive_to(waypoints[0])
    planner.done                           # True once no frontier with utility is left

`grid` holds `nav_msgs/OccupancyGrid` values as an integer array `[rows = y, cols = x]`:
-1 unknown, 0..100 occupancy (free at <= 25, occupied at >= 65 by default). `origin` is the
map-frame (x, y) of cell (0, 0)'s corner; the grid may grow and move its origin between
calls. Bad input raises `OnboardError` with a message naming the input.

## ROS 2

`dare_onboard.ros` reads `nav_msgs/OccupancyGrid` and a `PoseStamped`, `Odometry` or `Pose`
by their fields, so rclpy's messages and those of a bag read with `rosbags` both work:

    from dare_onboard import RosPlanner, load, path_message
    ros = RosPlanner(load())
    path = ros.plan(grid_msg, pose_msg)    # poses [N, 3]: the robot, then the waypoints
    msg = path_message(path, TYPES)        # a nav_msgs/Path of the classes in TYPES

A yaw of the grid's origin is honoured (the path comes back in the map frame); a tilted
origin, a pose in another frame, or a yaw that changes within an episode is refused.
`ros2_node.py` is a node on this adapter (see its docstring for how to run it).

What is tested, in dare-jax's CI: this folder is exported, imported in a Python environment
that holds NumPy alone and run on the example; the adapter replays a ROS 2 bag recorded from
a simulated episode and writes its Path messages to a new bag (`dare-jax onboard replay`),
rotated origins included; its sources are checked against Python {py}'s grammar. The rclpy
shell in `ros2_node.py` runs only where ROS 2 is installed and is not tested there.

Modules: {modules} (copied from dare-jax with their imports made relative).
'''
