"""The robot side: the exported onboard bundle (NumPy alone, Python 3.10) and the ROS adapter.

The shipped DARE weights are used throughout (no JAX in this file); the replay of a bag
recorded from a simulated episode is in tests/test_onboard.py, beside the simulator.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace as Msg

import numpy as np
import pytest

from dare_jax.cli import main
from dare_jax.core.shipped import shipped_weights
from dare_jax.deploy.bundle import example_grid, module_closure
from dare_jax.onboard.planner import OnboardError, OnboardPlanner
from dare_jax.onboard.ros import RosPlanner, path_message, read_occupancy_grid, yaw_quaternion

WEIGHTS = shipped_weights("dare-onboard")  # the onboard default: the one-step student


def quaternion(yaw: float, roll: float = 0.0) -> Msg:
    if roll:  # a rotation about x first, then yaw about z
        cr, sr, cy, sy = math.cos(roll / 2), math.sin(roll / 2), math.cos(yaw / 2), math.sin(yaw / 2)
        return Msg(x=sr * cy, y=sr * sy, z=cr * sy, w=cr * cy)
    x, y, z, w = yaw_quaternion(yaw)
    return Msg(x=x, y=y, z=z, w=w)


def rot(yaw: float) -> np.ndarray:
    return np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])


def grid_msg(grid, res, origin_xy, yaw=0.0, roll=0.0, frame="map", width=None):
    return Msg(header=Msg(stamp=Msg(sec=5, nanosec=7), frame_id=frame), data=np.asarray(grid, np.int8).reshape(-1),
               info=Msg(resolution=res, width=grid.shape[1] if width is None else width, height=grid.shape[0],
                        origin=Msg(position=Msg(x=float(origin_xy[0]), y=float(origin_xy[1]), z=0.0),
                                   orientation=quaternion(yaw, roll))))


def pose_msg(xy, yaw=0.0, frame="map"):
    return Msg(header=Msg(stamp=Msg(sec=5, nanosec=0), frame_id=frame),
               pose=Msg(position=Msg(x=float(xy[0]), y=float(xy[1]), z=0.0), orientation=quaternion(yaw)))


@pytest.fixture(scope="module")
def example():
    from dare_jax.core.weights import read_weights

    return example_grid(read_weights(WEIGHTS)[1]["graph"], seed=0)


# ---- the ROS adapter ----------------------------------------------------------------------------

@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_a_rotated_origin_is_honoured(example, yaw):
    """The same grid with its origin turned by ``yaw`` in the map frame: the same plan, turned."""
    grid, res, origin, robot = example["grid"], float(example["resolution"]), example["origin"], example["robot_xy"]
    want = OnboardPlanner.from_file(WEIGHTS, seed=4).plan(grid, res, origin, robot)
    ros = RosPlanner(OnboardPlanner.from_file(WEIGHTS, seed=4))
    path = ros.plan(grid_msg(grid, res, rot(yaw) @ origin, yaw), pose_msg(rot(yaw) @ robot, yaw=1.0))
    np.testing.assert_allclose(path.poses[0, :2], rot(yaw) @ robot, atol=1e-9)
    np.testing.assert_allclose(path.poses[1:, :2], want @ rot(yaw).T, atol=1e-9)
    assert path.frame_id == "map" and path.stamp == (5, 7)
    # each pose faces its next distinct point
    d = np.diff(path.poses[:, :2], axis=0)
    moving = np.abs(d).max(-1) > 1e-9
    np.testing.assert_allclose(np.cos(path.poses[:-1, 2][moving]), np.cos(np.arctan2(d[moving, 1], d[moving, 0])),
                               atol=1e-9)


def test_the_path_is_a_nav_msgs_path(example):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ros = RosPlanner(OnboardPlanner.from_file(WEIGHTS, seed=0))
    path = ros.plan(grid_msg(example["grid"], 0.4, example["origin"]), pose_msg(example["robot_xy"]))
    msg = path_message(path, ts.types)
    back = ts.deserialize_cdr(ts.serialize_cdr(msg, "nav_msgs/msg/Path"), "nav_msgs/msg/Path")
    assert back.header.frame_id == "map" and (back.header.stamp.sec, back.header.stamp.nanosec) == (5, 7)
    xy = np.array([[p.pose.position.x, p.pose.position.y] for p in back.poses])
    np.testing.assert_allclose(xy, path.poses[:, :2])
    yaw = [2 * math.atan2(p.pose.orientation.z, p.pose.orientation.w) for p in back.poses]
    np.testing.assert_allclose(np.cos(yaw), np.cos(path.poses[:, 2]), atol=1e-12)
    with pytest.raises(OnboardError, match="nav_msgs/msg/Path"):
        path_message(path, {})


def test_bad_messages_are_refused_by_name(example):
    grid, origin, robot = example["grid"], example["origin"], example["robot_xy"]
    ros = RosPlanner(OnboardPlanner.from_file(WEIGHTS))
    with pytest.raises(OnboardError, match="tilted out of the map's xy plane"):
        ros.plan(grid_msg(grid, 0.4, origin, roll=0.2), pose_msg(robot))
    with pytest.raises(OnboardError, match=r"data has 8800 values but info says 109 x 80 = 8720"):
        ros.plan(grid_msg(grid, 0.4, origin, width=109), pose_msg(robot))
    with pytest.raises(OnboardError, match="frame 'odom' but the grid in 'map'"):
        ros.plan(grid_msg(grid, 0.4, origin), pose_msg(robot, frame="odom"))
    bad = grid_msg(grid, 0.4, origin)
    bad.info.origin.orientation = Msg(x=0.0, y=0.0, z=0.0, w=0.0)
    with pytest.raises(OnboardError, match="not a unit quaternion"):
        ros.plan(bad, pose_msg(robot))
    with pytest.raises(OnboardError, match="has no field 'info.resolution'"):
        read_occupancy_grid(Msg(info=Msg(width=1, height=1)))
    with pytest.raises(OnboardError, match="PoseStamped, PoseWithCovarianceStamped, Odometry or Pose"):
        ros.plan(grid_msg(grid, 0.4, origin), Msg(header=None))
    ros.plan(grid_msg(grid, 0.4, origin, yaw=0.0), pose_msg(robot))
    with pytest.raises(OnboardError, match="yaw changed .* within an episode"):
        ros.plan(grid_msg(grid, 0.4, rot(0.3) @ origin, yaw=0.3), pose_msg(rot(0.3) @ robot))
    ros.reset()
    ros.plan(grid_msg(grid, 0.4, rot(0.3) @ origin, yaw=0.3), pose_msg(rot(0.3) @ robot))
    # an Odometry (pose.pose) is read too
    odom = Msg(header=Msg(stamp=Msg(sec=0, nanosec=0), frame_id="map"),
               pose=Msg(pose=pose_msg(rot(0.3) @ robot).pose, covariance=[0.0] * 36))
    ros.plan(grid_msg(grid, 0.4, rot(0.3) @ origin, yaw=0.3), odom)


# ---- the bundle -----------------------------------------------------------------------------------

def numpy_only_python(root: Path) -> Path:
    """A fresh virtual environment that can import numpy and nothing else of this one."""
    import numpy

    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root / "venv")], check=True)
    only = root / "only-numpy"
    only.mkdir()
    site = Path(numpy.__file__).resolve().parents[1]
    for name in ("numpy", "numpy.libs"):
        if (site / name).exists():
            (only / name).symlink_to(site / name)
    (site_dir,) = (root / "venv" / "lib").glob("python3*/site-packages")
    (site_dir / "only_numpy.pth").write_text(f"{only}\n")
    return root / "venv" / "bin" / "python"


def test_export_onboard_bundle_runs_with_numpy_alone(tmp_path, capsys):
    out = tmp_path / "robot" / "dare_onboard"
    assert main(["export-onboard", "dare-onboard", "--out", str(out)]) == 0
    capsys.readouterr()
    names = sorted(p.name for p in out.iterdir())
    assert names == ["README.md", "dare_onboard", "example.py", "example_grid.npz", "pyproject.toml", "ros2_node.py"]
    pkg = out / "dare_onboard"
    assert sorted(p.stem for p in pkg.glob("*.py") if p.stem != "__init__") == sorted(module_closure())
    assert (pkg / "weights.npz").read_bytes() == WEIGHTS.read_bytes() and (pkg / "weights.md").is_file()
    assert not [p for p in pkg.glob("*.py") if "from dare_jax" in p.read_text() or "import dare_jax" in p.read_text()]
    # a non-empty OUT is refused unless --force
    assert main(["export-onboard", "dare", "--out", str(out)]) == 1
    assert "exists and is not empty" in capsys.readouterr().err
    assert main(["export-onboard", str(tmp_path / "none.npz"), "--out", str(tmp_path / "x")]) == 1
    assert "no such weight file" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert main(["export-onboard", str(shipped_weights("ariadne")), "--out", str(tmp_path / "y")]) == 1
    assert "cannot run these weights" in capsys.readouterr().err and not (tmp_path / "y").exists()

    # Python 3.10: no newer syntax or standard-library API in the bundle (vermin)
    r = subprocess.run([sys.executable, "-c", "import sys, vermin; sys.exit(vermin.main())", "-t=3.10-", "--violations",
                        "--no-tips", "--eval-annotations", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr

    # a fresh environment with numpy alone: no dare-jax, no jax; the example plans
    py = numpy_only_python(tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    probe = textwrap.dedent("""
        import importlib.util, sys
        assert importlib.util.find_spec("numpy") is not None
        missing = [m for m in ("dare_jax", "jax", "scipy", "rosbags", "tyro") if importlib.util.find_spec(m) is None]
        print(len(missing))
    """)
    r = subprocess.run([str(py), "-s", "-c", probe], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert r.returncode == 0 and r.stdout.strip() == "5", r.stdout + r.stderr
    r = subprocess.run([str(py), "-s", "example.py"], capture_output=True, text=True, cwd=out, env=env, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().endswith("ok") and "waypoints (m, map frame)" in r.stdout
    # and from anywhere, with the folder on the path: the bundled weights are found
    r = subprocess.run([str(py), "-s", "-c", "import dare_onboard as d; p = d.load(); print(d.WEIGHTS.name)"],
                       capture_output=True, text=True, cwd=tmp_path, env=dict(env, PYTHONPATH=str(out)))
    assert r.returncode == 0 and r.stdout.strip() == "weights.npz", r.stderr
