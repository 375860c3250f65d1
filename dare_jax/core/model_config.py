"""Model configurations (docs/semantics.md, "The DARE policy"): ``paper``, ``cpu`` and ``test``.

Plain frozen dataclasses of ints and floats (NumPy-free even), so a config round-trips
through JSON in a run folder, a checkpoint or an exported weight file.
"""

from __future__ import annotations

import dataclasses
import math

from dare_jax.core.errors import DareError


# a field's declared type: the Python types its value may have, and the words of the error
_FIELD_TYPES = {"int": ((int,), "a whole number"), "float": ((int, float), "a finite number"),
                "bool": ((bool,), "true or false"), "str": ((str,), "a string")}


class JsonConfig:
    """to_dict / from_dict for the config dataclasses (unknown fields are an error)."""

    _kind = "config"

    def _check_types(self) -> None:
        """Each field holds a value of its declared type (a whole number where a float is
        declared is fine; NaN and infinities are not numbers here), so that a wrong value
        from ``--set`` or a sweep file is named at once, not by a comparison that fails later."""
        for f in dataclasses.fields(self):
            declared = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
            kinds, what = _FIELD_TYPES.get(declared, (None, None))
            v = getattr(self, f.name)
            if kinds is None:
                continue
            if (isinstance(v, bool) and bool not in kinds) or not isinstance(v, kinds) or \
                    (isinstance(v, float) and not math.isfinite(v)):
                raise DareError(f"{type(self).__name__}.{f.name} must be {what}, got {v!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise DareError(f"unknown {cls._kind} fields {sorted(unknown)}")
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class ModelConfig(JsonConfig):
    _kind = "model config"
    # graph encoder (the paper: d = 256, 6 layers, 4 heads, FFN 512, one cross-attention layer)
    node_dim: int = 5
    d_model: int = 256
    enc_layers: int = 6
    enc_heads: int = 4
    enc_ffn: int = 512
    # noise model (Chi et al.'s transformer for diffusion)
    noise_d: int = 256
    noise_layers: int = 8
    noise_heads: int = 4
    noise_ffn: int = 1024
    cond_hidden: int = 1024  # condition MLP 256 -> 1024 (Mish) -> 256
    dropout: float = 0.3  # attention / residual / FFN dropout of the noise model
    emb_dropout: float = 0.0  # on the action and condition embeddings
    # horizons and actions
    obs_horizon: int = 2  # To
    pred_horizon: int = 8  # Tp
    action_dim: int = 10  # two 5-way one-hots
    # diffusion
    diffusion_steps: int = 100  # K
    ddim_steps: int = 10
    # what the noise model predicts: "epsilon" (the paper, the authors) or "sample" (the clean
    # actions x0, as diffusers' prediction_type="sample"; the samplers turn it into epsilon)
    prediction: str = "epsilon"
    # the encoder multiplies the (x, y) features (the paper: metres / 192, so a 4 m hop is 0.02)
    # by this before its embedding: the same function class (export folds it into the
    # embedding), but directions become visible to the optimiser from the first steps
    coord_scale: float = 1.0
    # > 0 adds a linear read-out of the current belief feature over the robot's (2r + 1)^2
    # neighbour slots, trained with this weight times the cross-entropy of the expert's current
    # hop (direct supervision for the encoder). Exported files keep the head (params "hop");
    # the planners use it only with the sampler setting pick "head" (core.weights.PICKS)
    hop_loss: float = 0.0

    def __post_init__(self):
        self._check_types()
        for name in ("d_model", "enc_heads", "noise_d", "noise_heads", "enc_layers", "noise_layers",
                     "obs_horizon", "pred_horizon", "action_dim", "diffusion_steps", "ddim_steps"):
            if getattr(self, name) <= 0:
                raise DareError(f"ModelConfig.{name} must be positive, got {getattr(self, name)}")
        if self.d_model % self.enc_heads or self.noise_d % self.noise_heads:
            raise DareError("ModelConfig: d_model / noise_d must be divisible by their head counts")
        if self.action_dim % 2 or (self.action_dim // 2) % 2 == 0:
            raise DareError(f"ModelConfig.action_dim must be 2 * (2r + 1), got {self.action_dim}")
        if not 0 <= self.dropout < 1 or not 0 <= self.emb_dropout < 1:
            raise DareError("ModelConfig: dropout rates must lie in [0, 1)")
        if not self.hop_loss >= 0:
            raise DareError(f"ModelConfig.hop_loss must be 0 or positive, got {self.hop_loss}")
        if not self.coord_scale > 0:
            raise DareError(f"ModelConfig.coord_scale must be positive, got {self.coord_scale}")
        if self.prediction not in ("epsilon", "sample"):
            raise DareError(f"ModelConfig.prediction must be 'epsilon' or 'sample', got {self.prediction!r}")
        if self.ddim_steps > self.diffusion_steps:
            raise DareError("ModelConfig.ddim_steps cannot exceed diffusion_steps")



def student_layers(have: int, want: int, what: str = "noise-model") -> list[int]:
    """The teacher's layers (of the noise model, or of the encoder: ``what``) a distilled
    student of ``want`` of its ``have`` layers starts from, in order: evenly spaced, the first
    and (for two or more) the last kept."""
    if not 1 <= want <= have:
        raise DareError(f"a student has 1 to {have} {what} layers (its teacher's), not {want}")
    if want == 1:
        return [0]
    return [round(i * (have - 1) / (want - 1)) for i in range(want)]


# TrainConfig.distill_features of a student with fewer encoder layers than its teacher, unless set
THIN_ENCODER_FEATURES = 1.0


@dataclasses.dataclass(frozen=True)
class TrainConfig(JsonConfig):
    _kind = "train config"
    batch_size: int = 256
    steps: int = 150_000
    lr: float = 1e-4
    b1: float = 0.9
    b2: float = 0.95
    weight_decay: float = 1e-3
    warmup_steps: int = 2000
    grad_clip: float = 0.0  # global-norm clip; 0 = off (the authors do not clip)
    ema_power: float = 0.75
    ema_max: float = 0.9999
    val_fraction: float = 0.05  # episodes held out for validation
    val_every: int = 1000
    val_batches: int = 8
    rollout_every: int = 5000  # closed-loop check: the EMA policy drives a few episodes
    rollout_episodes: int = 8
    ckpt_every: int = 1000
    keep_best: int = 3
    log_every: int = 50
    node_bucket: int = 256  # packed node capacity is rounded up to a multiple of this
    compute_dtype: str = "float32"  # "bfloat16": mixed precision for the encoder's matmuls
    augment: bool = False  # a random lattice symmetry (rotation / flip) per training sample
    # noise draws per encoded observation: each sample's condition is encoded once and the
    # noise model is trained on this many (diffusion step, noise) pairs of it (MAR's
    # "diffusion batch multiplier"); the loss is their mean. 1: one draw, as the paper
    diffusion_batch: int = 1
    # distillation (``dare-jax distill``): 0 trains on the corpus's actions (behaviour cloning);
    # N > 0 trains the model (the student) to reproduce, from the same initial noise, a
    # teacher's N-step DDIM sample in its own ``ddim_steps``, the encoder frozen at the teacher's
    teacher_steps: int = 0
    distill_temperature: float = 0.5  # the initial noise's scale is drawn uniformly from [this, 1]
    # distillation with a trained encoder: > 0 trains the student's encoder (a student with
    # fewer encoder layers than its teacher needs it) on the sample loss plus this weight times
    # the relative squared error of its belief features against the teacher's; 0 freezes it
    distill_features: float = 0.0

    def __post_init__(self):
        self._check_types()
        for name in ("batch_size", "steps", "val_every", "ckpt_every", "log_every", "node_bucket",
                     "keep_best", "val_batches", "diffusion_batch"):
            if getattr(self, name) <= 0:
                raise DareError(f"TrainConfig.{name} must be positive, got {getattr(self, name)}")
        if self.lr <= 0:
            raise DareError(f"TrainConfig.lr must be positive, got {self.lr}")
        if self.teacher_steps < 0:
            raise DareError(f"TrainConfig.teacher_steps must be 0 (no teacher) or positive, got {self.teacher_steps}")
        if self.diffusion_batch > 1 and self.teacher_steps > 0:
            raise DareError("TrainConfig.diffusion_batch applies to behaviour cloning; distillation draws one "
                            "noise a sample")
        if not 0 <= self.distill_temperature <= 1:
            raise DareError(f"TrainConfig.distill_temperature must lie in [0, 1], got {self.distill_temperature}")
        if self.distill_features < 0 or (self.distill_features > 0 and self.teacher_steps == 0):
            raise DareError(f"TrainConfig.distill_features must be 0, or positive in a distillation (it weighs "
                            f"the student's feature error against its teacher's), got {self.distill_features}")

    @property
    def encoder_frozen(self) -> bool:
        """A distillation whose student keeps its teacher's encoder, without updates."""
        return self.teacher_steps > 0 and self.distill_features == 0



PRESETS: dict[str, tuple[ModelConfig, TrainConfig]] = {
    # the paper's sizes (~12.8 M parameters), the authors' optimiser settings
    "paper": (ModelConfig(), TrainConfig()),
    # a quarter of the encoder width, 4 + 4 layers: ~1/20 of the paper model's FLOPs per
    # sample, so one 2-core machine sees a few epochs of a 1000-episode corpus in a few hours
    # (what it gives up: capacity and the paper's 130 epochs; see README)
    "cpu": (ModelConfig(d_model=64, enc_layers=4, enc_heads=4, enc_ffn=128, noise_d=128, noise_layers=4,
                        noise_heads=4, noise_ffn=256, cond_hidden=256, dropout=0.1),
            TrainConfig(batch_size=64, steps=8000, lr=5e-4, warmup_steps=300, grad_clip=1.0,
                        val_every=250, val_batches=8, rollout_every=1000, rollout_episodes=8, ckpt_every=250,
                        log_every=10, node_bucket=512)),
    # tiny, for the test suite
    "test": (ModelConfig(d_model=32, enc_layers=2, enc_heads=2, enc_ffn=64, noise_d=32, noise_layers=2,
                         noise_heads=2, noise_ffn=64, cond_hidden=64, dropout=0.1, diffusion_steps=20,
                         ddim_steps=5),
             TrainConfig(batch_size=8, steps=20, lr=1e-3, warmup_steps=5, val_every=10, val_batches=2,
                         rollout_every=10, rollout_episodes=2, ckpt_every=5, keep_best=2, log_every=5,
                         node_bucket=64)),
}


def preset(name: str) -> tuple[ModelConfig, TrainConfig]:
    if name not in PRESETS:
        raise DareError(f"unknown config {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]
