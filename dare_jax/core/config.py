"""Static configuration: everything that sets a shape lives here.

Configs are frozen (hashable) dataclasses so ``jax.jit`` can treat them as static
arguments. Defaults are the numbers of the paper and the authors' code (docs/semantics.md).
"""

from __future__ import annotations

import dataclasses
import math

# The step cap of evaluation, demonstrations and the benches (the default of every command
# that runs episodes): Nearest, the longest of the classical planners, needs about 150 steps
# on the authors' maps, so a lower cap would turn its episodes into capped ones.
STEP_CAP = 256


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """World, sensor, frontier and episode settings (docs/semantics.md)."""

    cell_size: float = 0.4  # metres per belief cell
    map_h: int = 250  # cells (rows, y)
    map_w: int = 250  # cells (columns, x)
    sensor_range: float = 20.0  # metres
    n_rays: int = 720  # lidar rays, every 360/n_rays degrees
    node_resolution: float = 4.0  # metres between lattice nodes
    utility_range: float = 16.0  # metres (0.8 x sensor range)
    frontier_voxel: float = 1.6  # metres, frontier down-sampling voxel
    min_utility: int = 1  # a node observing <= this many frontier points has utility 0
    max_steps: int = 128  # episode step cap
    max_frontiers: int = 192  # padding of the down-sampled frontier list (max seen on 64 DARE maps: 106)
    neighbour_radius: int = 2  # lattice neighbours per axis (2 -> 5 x 5 block)
    sensor_footprint: int = 1  # 1: the documented lidar and the authors' last sensor.py (default);
    #   3: their earlier sensor.py ("3x3 aoe sensor", a ray reveals the 3 x 3 patch around
    #   each of its cells). With 1 every planner lands within 3% of the paper's Table I
    #   (NBVP aside); with 3 all travel 10-20% less (README, "Fidelity")

    def __post_init__(self):
        for name in ("map_h", "map_w", "n_rays", "max_steps", "max_frontiers"):
            if getattr(self, name) <= 0:
                raise ValueError(f"EnvConfig.{name} must be positive, got {getattr(self, name)}")
        if self.sensor_footprint not in (1, 3):
            raise ValueError(f"EnvConfig.sensor_footprint must be 1 or 3, got {self.sensor_footprint}")
        for name in ("sensor_range", "node_resolution", "utility_range", "frontier_voxel"):
            cells = getattr(self, name) / self.cell_size
            if abs(cells - round(cells)) > 1e-6 or round(cells) < 1:
                raise ValueError(
                    f"EnvConfig.{name}={getattr(self, name)} m is not a whole number of "
                    f"{self.cell_size} m cells"
                )

    # ---- derived sizes (cells) -------------------------------------------------------
    @property
    def sensor_cells(self) -> int:
        return round(self.sensor_range / self.cell_size)

    @property
    def node_cells(self) -> int:
        return round(self.node_resolution / self.cell_size)

    @property
    def utility_cells(self) -> int:
        return round(self.utility_range / self.cell_size)

    @property
    def voxel_cells(self) -> int:
        return round(self.frontier_voxel / self.cell_size)

    @property
    def lattice_h(self) -> int:
        """Lattice rows: nodes sit every ``node_cells`` cells from the start cell."""
        return math.ceil(self.map_h / self.node_cells)

    @property
    def lattice_w(self) -> int:
        return math.ceil(self.map_w / self.node_cells)

    @property
    def n_nodes(self) -> int:
        """Slots of the fixed lattice layout (valid nodes are a masked subset)."""
        return self.lattice_h * self.lattice_w

    @property
    def n_neighbours(self) -> int:
        return (2 * self.neighbour_radius + 1) ** 2

    @property
    def voxels_h(self) -> int:
        return math.ceil(self.map_h / self.voxel_cells) + 1

    @property
    def voxels_w(self) -> int:
        return math.ceil(self.map_w / self.voxel_cells) + 1

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def small_config(**overrides) -> EnvConfig:
    """A tiny world for tests: 60 x 60 cells (24 m), shorter sensor."""
    base = dict(map_h=60, map_w=60, sensor_range=8.0, n_rays=180, utility_range=6.4,
                max_steps=32, max_frontiers=64)
    base.update(overrides)
    return EnvConfig(**base)
