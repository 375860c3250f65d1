"""ARiADNE training configuration (discrete soft actor-critic): ``paper``, ``cpu`` and ``test``.

``paper`` holds the numbers of ARiADNE's public code (Cao et al., ICRA 2023) as the issue
lists them: Adam lr 1e-5, gamma 1, batch 128, replay 10 k transitions, hard target copies
every 64 updates, log alpha starting at -2, target entropy 0.05 x log(number of actions).
The encoder sizes are DARE's (docs/semantics.md, "The DARE policy": d 256, 6 layers, 4 heads, FFN 512); the
collection schedule (environments, steps between updates) is this port's choice.

Reward (per hop; ARiADNE: ``-hop / 64 + newly observed frontiers / 50 (+ 20 when done)``,
in its pixel units). ARiADNE's lidar reaches 80 px, this environment's 20 m, so one of its
pixels is taken as 0.25 m and its hop scale of 64 px becomes ``hop_scale_m = 16`` m (a 4 m
hop costs 0.25, an 8 m diagonal hop 0.71). Frontiers are counted as this environment's
down-sampled frontier points (1.6 m voxels, docs/semantics.md, "Frontiers and utility"): a point counts as observed
when its voxel held a frontier point before the hop and holds none after it;
``frontier_scale = 50`` points per unit of reward, as ARiADNE divides its (also
down-sampled) frontier count by 50. The completion bonus stays 20. All three are fields, so
a run can rescale them (``--set hop_scale_m=...``).
"""

from __future__ import annotations

import dataclasses
import math

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.core.model_config import JsonConfig, ModelConfig


@dataclasses.dataclass(frozen=True)
class RLConfig(JsonConfig):
    _kind = "RL config"
    # networks (the DARE graph encoder: GraphEncoder's layers and sizes)
    d_model: int = 256
    enc_layers: int = 6
    enc_heads: int = 4
    enc_ffn: int = 512
    # soft actor-critic
    lr: float = 1e-5  # Adam, policy and critics
    alpha_lr: float = 1e-5  # Adam, log alpha
    gamma: float = 1.0
    batch_size: int = 128
    replay_size: int = 10_000
    target_every: int = 64  # hard copy of the critics into the targets every this many updates
    log_alpha_init: float = -2.0
    target_entropy_scale: float = 0.05  # target entropy = scale * log(number of actions)
    grad_clip: float = 0.0  # global-norm clip; 0 = off
    # collection: per iteration, every environment takes `collect_steps` hops (vmap), then
    # `updates` SAC updates run once the replay holds `warmup` transitions
    n_envs: int = 16
    collect_steps: int = 4
    updates: int = 1
    warmup: int = 2000
    allow_stay: bool = False  # the self edge as an action (a zero-length hop; only when no other edge)
    # the pointer's scores centred over the allowed actions before ARiADNE's 10 tanh clip
    # (not in its code). The softmax ignores a common shift of the scores but the clip does
    # not: without centring, the entropy bonus drove the common score to about -13 within
    # ~100 updates of the cpu preset, every logit sat at -10, tanh's gradient vanished and
    # the policy stayed uniform. False (the default, for files and runs from
    # before the field) is ARiADNE's pointer exactly; every preset sets True.
    pointer_centre: bool = False
    # speed only (same function): the networks see a batch's valid nodes packed into
    # batch x pack_rows rows, not every lattice slot; a batch with more nodes tries
    # pack_rows x 2, x 4, ... (pack_levels layouts in all), then the lattice layout
    # (rl.networks.switch_layout); pack_rows 0 = always the lattice layout
    pack_rows: int = 64
    pack_levels: int = 3
    # reward (see the module docstring)
    hop_scale_m: float = 16.0
    frontier_scale: float = 50.0
    finish_bonus: float = 20.0
    # world
    map_cells: int = 250  # square maps of this many cells per side
    max_steps: int = 128  # episode cap (a truncation: the last transition bootstraps)
    max_frontiers: int = 192
    maps: str = "generated:64:0"  # default training maps (--maps overrides)
    # logging and checkpoints (in iterations)
    log_every: int = 50
    ckpt_every: int = 500

    def __post_init__(self):
        self._check_types()
        for name in ("d_model", "enc_layers", "enc_heads", "enc_ffn", "batch_size", "replay_size", "target_every",
                     "n_envs", "collect_steps", "map_cells", "max_steps", "max_frontiers", "log_every", "ckpt_every"):
            if getattr(self, name) <= 0:
                raise DareError(f"RLConfig.{name} must be positive, got {getattr(self, name)}")
        if self.pack_levels <= 0:
            raise DareError(f"RLConfig.pack_levels must be positive, got {self.pack_levels}")
        if self.pack_rows < 0:
            raise DareError(f"RLConfig.pack_rows must be >= 0 (0 = lattice layout), got {self.pack_rows}")
        if self.d_model % self.enc_heads:
            raise DareError(f"RLConfig.d_model {self.d_model} must be divisible by enc_heads {self.enc_heads}")
        if self.lr <= 0 or self.alpha_lr <= 0:
            raise DareError("RLConfig: learning rates must be positive")
        if not 0 <= self.gamma <= 1:
            raise DareError(f"RLConfig.gamma must lie in [0, 1], got {self.gamma}")
        if self.updates < 0 or self.warmup < 0:
            raise DareError("RLConfig: updates and warmup cannot be negative")
        if self.n_envs * self.collect_steps > self.replay_size:
            raise DareError(f"RLConfig: one iteration collects {self.n_envs * self.collect_steps} transitions, "
                            f"more than the replay holds ({self.replay_size})")
        if self.hop_scale_m <= 0 or self.frontier_scale <= 0:
            raise DareError("RLConfig: hop_scale_m and frontier_scale must be positive")

    def model_config(self) -> ModelConfig:
        """The DARE ModelConfig whose encoder fields these are (the rest stay defaults)."""
        return ModelConfig(d_model=self.d_model, enc_layers=self.enc_layers, enc_heads=self.enc_heads,
                           enc_ffn=self.enc_ffn)

    def env_config(self) -> EnvConfig:
        return EnvConfig(map_h=self.map_cells, map_w=self.map_cells, max_steps=self.max_steps,
                         max_frontiers=self.max_frontiers)

    def n_actions(self, cfg: EnvConfig) -> int:
        return cfg.n_neighbours - (0 if self.allow_stay else 1)

    def target_entropy(self, cfg: EnvConfig) -> float:
        return self.target_entropy_scale * math.log(self.n_actions(cfg))


PRESETS: dict[str, RLConfig] = {
    "paper": RLConfig(pointer_centre=True),
    # an eighth of the width, 2 layers, batch 32, 128 hops and 2 updates per iteration, a
    # higher learning rate: what 2 CPU cores train in an hour (an update takes about 0.05 s
    # on graphs of ~28 nodes and 0.3 s on the ~170 of a policy that explores; at d 64 x 4
    # layers, batch 64, an update took 1.2-8.8 s: docs/experiments)
    "cpu": RLConfig(d_model=32, enc_layers=2, enc_heads=4, enc_ffn=64, lr=3e-4, alpha_lr=3e-4, batch_size=32,
                    replay_size=10_000, n_envs=32, collect_steps=4, updates=2, warmup=1024, log_every=10,
                    ckpt_every=50, pointer_centre=True),
    # tiny, for the test suite: a 40 m world, seconds
    "test": RLConfig(d_model=16, enc_layers=1, enc_heads=2, enc_ffn=32, lr=1e-3, alpha_lr=1e-2, batch_size=8,
                     replay_size=64, target_every=4, n_envs=2, collect_steps=2, updates=1, warmup=4,
                     map_cells=100, max_steps=24, max_frontiers=96, maps="generated:4:0", log_every=2, pack_rows=32,
                     pointer_centre=True,
                     ckpt_every=2),
}


def rl_preset(name: str) -> RLConfig:
    if name not in PRESETS:
        raise DareError(f"unknown RL config {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]
