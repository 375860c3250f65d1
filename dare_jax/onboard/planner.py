"""The onboard DARE planner: exported weights + an occupancy grid -> waypoints (NumPy only).

::

    planner = OnboardPlanner.from_file("weights.npz", seed=0)
    planner.reset()                       # a new episode: the next pose anchors the lattice
    while exploring:
        wps = planner.plan(grid, resolution, origin, robot_xy)   # [Tp - To + 1, 2] metres, map frame
        drive_to(wps[0])

``grid`` follows ROS ``nav_msgs/OccupancyGrid``: integer array [rows = y, cols = x], -1
unknown, 0..100 occupancy; a cell is free at <= ``free_threshold``, occupied at >=
``occupied_threshold``, unknown in between. ``origin`` is the world (x, y) of cell (0, 0)'s
corner. Each call builds the graph (``onboard.graph``), encodes it, denoises
``pred_horizon`` hops with DDIM (those of steps t-1 .. t+6: token 0 re-predicts the hop
already taken), and returns the hops from the current step on as node positions (cell
centres); the first is always an edge of the robot's node (when the decoded hop is not, the
neighbour best matching the next 3 hops' directions, as ``model.planner.fallback_choice``).
State kept between calls: the lattice anchor, the previous belief feature (observation
horizon 2; the first call repeats its own), the visited nodes and the sampling RNG. The
sampler settings (votes, temperature, hot-after, pick) are the file's unless given: with
``votes`` V > 1 it samples V plans and drives the hop most choose, or with ``pick="head"``
the one the file's hop head scores highest (``pick="head-escape"``: but the majority on a
node stood on ``hot_after`` times or more; ``model.planner``).
``planner.done`` is True once the last graph had no utility left (exploration complete);
``planner.last`` holds that call's graph, decoded hops (and each sample's first hop) and
timings (ms).
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from dare_jax.core.actions import decode_actions
from dare_jax.core.model_config import ModelConfig
from dare_jax.core.weights import (
    HEAD_PICKS,
    SamplerError,
    WeightsError,
    is_ariadne_file,
    read_weights,
    sampler_settings,
    unflatten,
)
from dare_jax.onboard.graph import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    GraphSettings,
    OnboardError,
    build_graph,
    static_tables,
)
from dare_jax.onboard.model import Policy

__all__ = ["OnboardPlanner", "OnboardError", "OnboardWeightsError", "occupancy_to_belief"]


class OnboardWeightsError(OnboardError, WeightsError):
    """A weight file the onboard planner cannot use."""


def occupancy_to_belief(grid: np.ndarray, free_threshold: int = 25, occupied_threshold: int = 65) -> np.ndarray:
    """OccupancyGrid values -> belief int8 (-1 unknown, 0 free, 1 occupied): free at
    0..``free_threshold``, occupied from ``occupied_threshold``, unknown otherwise.
    An int8 grid (the message's type) is read as bytes, where -1 is 255: two comparisons."""
    grid = np.asarray(grid)
    if grid.dtype != np.int8 or not 0 <= free_threshold < occupied_threshold <= 127:
        belief = np.full(grid.shape, UNKNOWN, np.int8)
        belief[(grid >= 0) & (grid <= free_threshold)] = FREE
        belief[grid >= occupied_threshold] = OCCUPIED
        return belief
    belief = np.less_equal(grid.view(np.uint8), free_threshold).view(np.int8)  # 1: free
    occupied = np.greater_equal(grid, occupied_threshold).view(np.int8)
    belief += occupied  # free 1, occupied 2, unknown 0
    belief += occupied
    belief -= 1
    return belief


@functools.lru_cache(maxsize=64)
def _graph_settings(resolution: float, node_resolution: float, utility_range: float, frontier_voxel: float,
                    min_utility: int, radius: int, max_frontiers) -> GraphSettings:
    """A planner's graph settings at a grid resolution (built once per combination)."""
    return GraphSettings(
        node_cells=int(_metres_in_cells(node_resolution, resolution, "node_resolution", True)),
        cell_size=resolution,
        utility_cells=_metres_in_cells(utility_range, resolution, "utility_range", False),
        voxel_cells=max(1, int(round(frontier_voxel / resolution))),
        min_utility=min_utility, neighbour_radius=radius, max_frontiers=max_frontiers)


def _finite_pair(value, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise OnboardError(f"{what} must be two numbers (x, y), got {value!r}") from None
    if a.shape != (2,):
        raise OnboardError(f"{what} must be two numbers (x, y), got {a.shape[0]} values")
    if not np.isfinite(a).all():
        raise OnboardError(f"{what} is not finite: {tuple(a.tolist())}")
    return a


def _metres_in_cells(metres: float, res: float, what: str, whole: bool) -> float:
    cells = metres / res
    if whole and (abs(cells - round(cells)) > 1e-6 * max(1.0, cells) or round(cells) < 1):
        raise OnboardError(f"{what} of {metres} m is not a whole number of {res} m cells")
    return float(round(cells)) if whole else cells


class OnboardPlanner:
    """DARE on a robot: ``plan(grid, resolution, origin, robot_xy) -> waypoints [Tp - To + 1, 2]``."""

    def __init__(self, arrays: dict, manifest: dict, *, node_resolution: float | None = None,
                 utility_range: float | None = None, sensor_range: float | None = None,
                 frontier_voxel: float | None = None, min_utility: int | None = None,
                 free_threshold: int = 25, occupied_threshold: int = 65, ddim_steps: int | None = None,
                 seed: int | None = 0, robot_search_cells: int = 1, max_frontiers: int | None = None,
                 votes: int | None = None, temperature: float | None = None, hot_after: int | None = None,
                 pick: str | None = None):
        if is_ariadne_file(manifest):
            raise OnboardWeightsError("these are ARiADNE weights; the onboard planner runs DARE's")
        try:
            self.mc = ModelConfig.from_dict(manifest["model"])
            sched = np.asarray(manifest["schedule"]["alphas_cumprod"], np.float32)
            graph = dict(manifest["graph"])
            self.policy = Policy(unflatten(arrays), self.mc, sched,
                                 ddim_steps or manifest["schedule"].get("ddim_steps") or self.mc.ddim_steps)
        except OnboardError:
            raise
        except Exception as e:  # noqa: BLE001 - any mismatch of arrays and manifest
            raise OnboardWeightsError(f"the weights do not fit their manifest ({type(e).__name__}: {e})") from None
        try:
            self.votes, self.temperature, self.hot_after, self.pick = sampler_settings(
                manifest["schedule"], votes, temperature, hot_after, pick)
        except SamplerError as e:
            raise OnboardError(str(e)) from None
        if self.pick in HEAD_PICKS and self.policy.hop is None:
            raise OnboardWeightsError(f"pick '{self.pick}' needs weights with a hop head, and these have none "
                                      "(pick 'majority')")
        self.radius = int(graph.get("neighbour_radius", 2))
        if self.mc.action_dim != 2 * (2 * self.radius + 1):
            raise OnboardWeightsError(f"model action_dim {self.mc.action_dim} does not fit neighbour_radius "
                                      f"{self.radius}")
        if not 0 <= free_threshold < occupied_threshold <= 100:
            raise OnboardError(f"need 0 <= free_threshold < occupied_threshold <= 100, got {free_threshold}, "
                               f"{occupied_threshold}")
        self.trained_graph = graph
        self.node_resolution = float(node_resolution or graph.get("node_resolution", 4.0))
        if utility_range is None:
            utility_range = 0.8 * sensor_range if sensor_range is not None else graph.get("utility_range", 16.0)
        self.utility_range = float(utility_range)
        self.frontier_voxel = float(frontier_voxel or graph.get("frontier_voxel", 1.6))
        self.min_utility = int(graph.get("min_utility", 1) if min_utility is None else min_utility)
        for name in ("node_resolution", "utility_range", "frontier_voxel"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise OnboardError(f"{name} must be a positive number of metres, got {getattr(self, name)}")
        self.free_threshold, self.occupied_threshold = int(free_threshold), int(occupied_threshold)
        self.seed = seed
        self.robot_search_cells = int(robot_search_cells)
        self.max_frontiers = max_frontiers
        self.last: dict = {}
        self.reset()
        try:  # build the line-of-sight tables of the trained cell size now, not in the first plan()
            static_tables(self.settings_for(float(graph.get("cell_size", 0.4))))
        except OnboardError:
            pass

    @classmethod
    def from_file(cls, path, **settings) -> "OnboardPlanner":
        """A planner from an exported ``.npz`` (``dare_jax.model.export``); settings as ``__init__``."""
        try:
            arrays, manifest = read_weights(path)
        except WeightsError as e:
            raise OnboardWeightsError(str(e)) from None
        return cls(arrays, manifest, **settings)

    def reset(self) -> None:
        """A new episode: forget the anchor, the observation queue and the visited nodes."""
        self.anchor: np.ndarray | None = None  # world (x, y) of the lattice origin node
        self.prev_feature: np.ndarray | None = None
        self.visited: set[tuple[int, int]] = set()
        self.visits: dict[tuple[int, int], int] = {}  # plan calls made standing on each node
        self.rng = np.random.default_rng(self.seed)
        self.steps = 0
        self.last = {}

    @property
    def done(self) -> bool:
        """The last planned graph had no node with utility (exploration complete)."""
        return bool(self.last.get("done", False))

    # ---- one planning cycle ----------------------------------------------------------------

    def settings_for(self, resolution: float) -> GraphSettings:
        return _graph_settings(float(resolution), self.node_resolution, self.utility_range, self.frontier_voxel,
                               self.min_utility, self.radius, self.max_frontiers)

    def belief(self, grid) -> np.ndarray:
        """Check an OccupancyGrid array and convert it to a belief (-1/0/1)."""
        if not isinstance(grid, np.ndarray):
            try:
                grid = np.asarray(grid)
            except Exception:  # noqa: BLE001
                raise OnboardError(f"grid must be a 2-D integer array, got {type(grid).__name__}") from None
        if grid.ndim != 2:
            raise OnboardError(f"grid must be 2-D [rows = y, cols = x], got shape {grid.shape} "
                               "(reshape OccupancyGrid.data to (info.height, info.width))")
        if grid.size == 0:
            raise OnboardError(f"grid is empty (shape {grid.shape})")
        if grid.dtype.kind not in "iu":
            raise OnboardError(f"grid must hold integers (OccupancyGrid int8 -1..100), got dtype {grid.dtype}")
        lo, hi = int(grid.min()), int(grid.max())
        if lo < -1 or hi > 100:
            raise OnboardError(f"grid values must lie in -1..100 (OccupancyGrid), found {lo}..{hi}")
        return occupancy_to_belief(grid, self.free_threshold, self.occupied_threshold)

    def _robot_cell(self, belief: np.ndarray, robot_xy: np.ndarray, origin: np.ndarray, res: float):
        h, w = belief.shape
        cx, cy = (int(math.floor(v)) for v in (robot_xy - origin) / res)
        if not (0 <= cx < w and 0 <= cy < h):
            raise OnboardError(f"robot pose ({robot_xy[0]:.3f}, {robot_xy[1]:.3f}) m lies outside the grid "
                               f"(cell ({cx}, {cy}); the grid has {w} x {h} cells from origin "
                               f"({origin[0]:.3f}, {origin[1]:.3f}) m at {res} m)")
        if belief[cy, cx] == FREE:
            return cx, cy
        r = self.robot_search_cells
        y0, y1, x0, x1 = max(cy - r, 0), min(cy + r + 1, h), max(cx - r, 0), min(cx + r + 1, w)
        ys, xs = np.nonzero(belief[y0:y1, x0:x1] == FREE)
        if ys.shape[0] == 0:
            what = {UNKNOWN: "unknown", OCCUPIED: "occupied"}[int(belief[cy, cx])]
            raise OnboardError(f"no free cell under the robot at ({robot_xy[0]:.3f}, {robot_xy[1]:.3f}) m: cell "
                               f"({cx}, {cy}) is {what} and no free cell lies within {r} cells")
        d2 = (xs + x0 - cx) ** 2 + (ys + y0 - cy) ** 2
        i = int(np.argmin(d2))
        return int(xs[i] + x0), int(ys[i] + y0)

    def plan(self, grid, resolution: float, origin, robot_xy, noise: np.ndarray | None = None) -> np.ndarray:
        """Waypoints float64[Tp - To + 1, 2]: world (x, y) of the nodes after each predicted hop (the
        first is the one to drive to). ``noise``: explicit initial DDIM noise [Tp, A], or
        [votes, Tp, A] with ``votes`` > 1 (then the hop most samples choose is driven, or with
        ``pick`` "head" the samples' hop the hop head scores highest, ties to the earliest
        sample, and its sample's path is returned, as ``model.planner``; "head-escape" is
        the head's choice but the majority's on a node stood on ``hot_after`` times or more). With a
        ``temperature`` other than 1 the noise (drawn or given) is scaled by it, or by 1 on a node
        this planner has stood on ``hot_after`` times (``model.planner``)."""
        t0 = time.perf_counter()
        try:
            res = float(resolution)
        except (TypeError, ValueError):
            raise OnboardError(f"resolution must be a number of metres per cell, got {resolution!r}") from None
        if not (math.isfinite(res) and res > 0):
            raise OnboardError(f"resolution must be a positive number of metres per cell, got {resolution!r}")
        origin = _finite_pair(origin, "origin")
        robot_xy = _finite_pair(robot_xy, "robot_xy")
        belief = self.belief(grid)
        settings = self.settings_for(res)
        rcell = self._robot_cell(belief, robot_xy, origin, res)
        if self.anchor is None:
            anchor = origin + (np.asarray(rcell, np.float64) + 0.5) * res
        else:
            anchor = self.anchor
        anchor_cell = np.floor((anchor - origin) / res).astype(np.int64)
        g = build_graph(belief, anchor_cell, rcell, self.visited, settings)
        self.anchor = anchor
        here = tuple(int(v) for v in g.ij[g.robot])
        self.visited.add(here)
        self.visits[here] = self.visits.get(here, 0) + 1
        t1 = time.perf_counter()
        feat = self.policy.encoder(g.features, g.nbr, g.edge, g.robot)
        t2 = time.perf_counter()
        prev = feat if self.prev_feature is None else self.prev_feature
        cond = np.empty((2, feat.shape[0]), np.float32)
        cond[0], cond[1] = prev, feat
        if noise is not None and self.votes > 1:
            noise = np.asarray(noise)
            if noise.shape[0] != self.votes:
                raise OnboardError(f"noise for {self.votes} votes needs shape [{self.votes}, Tp, A], got {noise.shape}")
        if self.temperature != 1.0:  # x_T = temperature * eps, eps ~ N(0, I) drawn or given
            temp = 1.0 if self.hot_after and self.visits[here] >= self.hot_after else self.temperature
            shape = (self.votes, self.policy.mc.pred_horizon, self.policy.mc.action_dim)
            eps = self.rng.standard_normal(shape, dtype=np.float32) if noise is None else \
                np.asarray(noise, np.float32).reshape(shape)
            noise = (np.float32(temp) * eps).astype(np.float32)
            noise = noise if self.votes > 1 else noise[0]
        xs = self.policy.sample(cond, noise=noise, rng=self.rng, votes=self.votes)  # [votes, Tp, A]
        all_hops = decode_actions(xs, self.radius)[:, self.policy.mc.obs_horizon - 1:]  # steps t, t+1, ... (token 0 is t-1)
        decoded_all = all_hops[:, 0].tolist()
        ok_all = g.edge[g.robot, all_hops[:, 0]].tolist()
        ks = [d if ok else fallback_choice(h, g.edge[g.robot], g.offsets, settings.self_slot)
              for d, ok, h in zip(decoded_all, ok_all, all_hops)]
        escape = self.pick == "head-escape" and self.visits[here] >= self.hot_after  # the majority on a hot node
        if self.pick in HEAD_PICKS and not escape and len(ks) > 1:  # the head's best sample, ties to the earliest
            best = int(np.argmax(self.policy.hop_logits(feat)[ks]))
        else:
            counts = [ks.count(k) for k in ks]
            best = counts.index(max(counts))  # the most chosen hop, ties to the earliest sample
        k, x, hops, decoded, ok = ks[best], xs[best], all_hops[best], decoded_all[best], ok_all[best]
        hops[0] = k
        self.prev_feature = feat
        self.steps += 1
        steps = np.cumsum(g.offsets[hops] * settings.node_cells, axis=0)  # (dx, dy) cells
        cells = g.cells[g.robot][None, :] + steps
        waypoints = origin[None, :] + (cells + 0.5) * res
        t3 = time.perf_counter()
        self.last = {"graph": g, "belief_feature": feat, "actions": x, "hops": hops, "decoded_first": decoded,
                     "sample_hops": ks,
                     "fallback": not ok, "done": g.done, "robot_cell": rcell, "anchor_cell": anchor_cell,
                     "timings_ms": {"graph": 1e3 * (t1 - t0), "encoder": 1e3 * (t2 - t1),
                                    "sampler": 1e3 * (t3 - t2), "total": 1e3 * (t3 - t0)}}
        return waypoints


def fallback_choice(hops: np.ndarray, edges: np.ndarray, offsets: np.ndarray, self_slot: int) -> int:
    """The neighbour whose direction best matches the first 3 hops (weights 3, 2, 1; "stay"
    hops carry no direction) among the robot's edges; self when it has none (float32, as
    ``dare_jax.model.planner.fallback_choice``)."""
    off = offsets.astype(np.float32)
    ang = np.arctan2(off[:, 1], off[:, 0])
    moving = np.any(off != 0, -1)
    h = np.asarray(hops[:3])
    w = np.array([3.0, 2.0, 1.0], np.float32)[: h.shape[0]] * moving[h]
    pi = np.float32(np.pi)
    diff = np.abs((ang[:, None] - ang[h][None, :] + pi) % (2 * pi) - pi)
    score = (diff * w).sum(-1) / max(np.float32(w.sum()), np.float32(1e-9))
    ok = np.asarray(edges, bool) & moving
    if not ok.any():
        return int(self_slot)
    return int(np.argmin(np.where(ok, score, np.inf)))
