"""Configuration of world-model jobs: one YAML file -> a tree of frozen dataclasses.

Sizes default per model kind (``model.kind``): a section left out of the YAML gets the anchor's values
(PlaNet-ClothPick for ``rssm``, the dissertation's TransDreamer adaptation for ``tssm``), so a config file only
has to say what differs. Every inconsistency raises :class:`clothwm.config.ConfigError` naming the key.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal


from clothwm.config import ConfigError, apply_overrides, check, from_dict, read_yaml, to_dict

# Observation fields a model may read or reconstruct, with their channel counts and value kind.
FIELDS: dict[str, tuple[int, str]] = {
    "rgb": (3, "uint8"),
    "depth": (1, "depth"),
    "mask": (1, "binary"),
    "goal_rgb": (3, "uint8"),
    "goal_mask": (1, "binary"),
}
ACTION_DIM = 4


@dataclasses.dataclass(frozen=True)
class ImageConfig:
    """Which dataset fields are stacked (in order) into the model's input and output images."""

    size: int = 64  # image side in pixels: the dataset's image_size; the decoder must output this size
    inputs: tuple[str, ...] = ("rgb",)  # fields stacked into the encoder input: rgb, depth, mask, goal_rgb, goal_mask
    outputs: tuple[str, ...] = ("rgb",)  # fields stacked into the decoder's reconstruction target
    depth_range: tuple[float, float] = (1.0, 1.6)  # metres mapped linearly onto [-0.5, 0.5], clipped

    def __post_init__(self):
        check(self.size >= 8, "size", f"must be >= 8, got {self.size}")
        for key in ("inputs", "outputs"):
            names = getattr(self, key)
            check(len(names) > 0, key, "needs at least one field")
            for n in names:
                check(n in FIELDS, key, f"unknown field {n!r} (known: {', '.join(FIELDS)})")
        lo, hi = self.depth_range
        check(hi > lo, "depth_range", f"needs max > min, got {self.depth_range}")

    @property
    def in_channels(self) -> int:
        return sum(FIELDS[n][0] for n in self.inputs)

    @property
    def out_channels(self) -> int:
        return sum(FIELDS[n][0] for n in self.outputs)


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Conv stack (VALID padding); the flattened final map is the embedding."""

    channels: tuple[int, ...] = (32, 64, 128, 256)  # output channels of each conv layer
    kernels: tuple[int, ...] = (4, 4, 4, 4)  # kernel size of each conv layer (one per channels entry)
    stride: int = 2  # stride of every conv layer
    act: Literal["relu", "elu"] = "relu"  # activation after every conv layer

    def __post_init__(self):
        check(len(self.channels) > 0, "channels", "needs at least one layer")
        check(len(self.kernels) == len(self.channels), "kernels",
              f"needs one kernel per channel entry ({len(self.channels)}), got {len(self.kernels)}")
        check(all(c > 0 for c in self.channels), "channels", "must be positive")
        check(self.stride >= 1, "stride", "must be >= 1")

    def out_size(self, size: int) -> int:
        for k in self.kernels:
            size = (size - k) // self.stride + 1
        return size


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    """Dense -> 1x1 map of ``embed`` channels -> transposed convs (``kernels``, one more than ``channels``)."""

    embed: int = 1024  # width of the dense layer, reshaped to a 1x1 map of this many channels
    channels: tuple[int, ...] = (128, 64, 32)  # output channels of each transposed conv but the last (image channels)
    kernels: tuple[int, ...] = (5, 5, 6, 6)  # kernel size of each transposed conv (len(channels) + 1 entries)
    stride: int = 2  # stride of every transposed conv
    act: Literal["relu", "elu"] = "relu"  # activation between transposed convs (none after the dense layer or the last)
    loss: Literal["mse", "nll"] = "mse"  # mse: squared error summed over pixels; nll: Gaussian with sigma
    sigma: float = 0.5  # fixed std of the Gaussian image likelihood (loss: nll)

    def __post_init__(self):
        check(self.embed > 0, "embed", "must be positive")
        check(len(self.kernels) == len(self.channels) + 1, "kernels",
              f"needs len(channels) + 1 = {len(self.channels) + 1} entries, got {len(self.kernels)}")
        check(self.sigma > 0, "sigma", "must be positive")

    def out_size(self) -> int:
        size = 1
        for k in self.kernels:
            size = (size - 1) * self.stride + k
        return size


@dataclasses.dataclass(frozen=True)
class RSSMConfig:
    deter: int = 200  # GRU (deterministic) state size
    stoch: int = 30  # Gaussian latent (stochastic) state size
    hidden: int = 200  # width of the state-action embedding and of the prior / posterior hidden layers
    min_std: float = 0.1  # added to the softplus std of the prior and the posterior
    unroll: int = 1  # time steps per iteration of the compiled scan over a sequence (speed only, same results)

    def __post_init__(self):
        for k in ("deter", "stoch", "hidden", "unroll"):
            check(getattr(self, k) > 0, k, "must be positive")
        check(self.min_std >= 0, "min_std", "must be >= 0")


@dataclasses.dataclass(frozen=True)
class TSSMConfig:
    d_model: int = 600  # token and hidden-state width (even: sin / cos position blocks)
    layers: int = 4  # transformer layers
    heads: int = 8  # attention heads per layer
    head_dim: int = 64  # width of each head (q, k, v are heads * head_dim wide)
    ffn: int = 1024  # hidden width of each layer's ReLU feed-forward block
    hidden: int = 600  # posterior / prior MLP width
    dropout: float = 0.1  # on the transformer input and each attention / FFN output (training only)
    attn_dropout: float = 0.0  # on the attention probabilities (training only)
    stoch: Literal["gaussian", "categorical"] = "gaussian"  # latent: Gaussian, or categoricals (straight-through)
    stoch_size: int = 32  # Gaussian dims, or number of categorical variables
    classes: int = 32  # categorical classes per variable

    def __post_init__(self):
        for k in ("d_model", "layers", "heads", "head_dim", "ffn", "hidden", "stoch_size", "classes"):
            check(getattr(self, k) > 0, k, "must be positive")
        check(self.d_model % 2 == 0, "d_model", f"must be even (sin/cos position blocks), got {self.d_model}")
        check(0.0 <= self.dropout < 1.0, "dropout", "must be in [0, 1)")
        check(0.0 <= self.attn_dropout < 1.0, "attn_dropout", "must be in [0, 1)")

    @property
    def stoch_flat(self) -> int:
        return self.stoch_size * (self.classes if self.stoch == "categorical" else 1)


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    layers: int = 2  # hidden layers of the reward MLP (0: linear)
    units: int = 200  # width of each hidden layer
    act: Literal["relu", "elu"] = "relu"  # activation between layers
    loss: Literal["mse", "nll"] = "mse"  # nll: Gaussian with unit sigma

    def __post_init__(self):
        check(self.layers >= 0, "layers", "must be >= 0")
        check(self.units > 0, "units", "must be positive")


_DEFAULTS = {
    "rssm": dict(
        encoder=EncoderConfig(),
        decoder=DecoderConfig(),
        reward=RewardConfig(),
    ),
    "tssm": dict(
        encoder=EncoderConfig(channels=(48, 96, 192, 384), act="elu"),
        decoder=DecoderConfig(embed=1536, channels=(192, 96, 48), act="elu", loss="nll"),
        reward=RewardConfig(layers=4, units=400, act="elu", loss="nll"),
    ),
}


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    kind: Literal["rssm", "tssm"] = "tssm"  # rssm: PlaNet-ClothPick's RSSM; tssm: the dissertation's TransDreamer TSSM
    image: ImageConfig = ImageConfig()  # image size and the fields read and reconstructed
    encoder: EncoderConfig | None = None  # conv encoder; null: the defaults of kind
    decoder: DecoderConfig | None = None  # transposed-conv decoder; null: the defaults of kind
    reward: RewardConfig | None = None  # reward MLP; null: the defaults of kind
    rssm: RSSMConfig = RSSMConfig()  # transition sizes used when kind is rssm
    tssm: TSSMConfig = TSSMConfig()  # transition sizes used when kind is tssm
    # Arithmetic of the convolutions and dense layers (dense layers accumulate in float32); parameters, LayerNorm,
    # distributions and losses stay float32, so checkpoints are the same either way. bfloat16 halves the memory
    # traffic of the image stacks.
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    # What dense layers hand to the next layer -- MLP hidden layers and the TSSM's residual stream, attention values
    # and key/value caches; heads' outputs (distributions, rewards, images), states' stochastic parts and losses stay
    # float32. bfloat16 (needs compute_dtype bfloat16) halves the memory traffic between layers: a GPU setting for
    # planning (docs/planners.md); on XLA's CPU backend bfloat16-output dots run slower than float32-output ones.
    activation_dtype: Literal["float32", "bfloat16"] = "float32"

    def __post_init__(self):
        check(self.activation_dtype == "float32" or self.compute_dtype == "bfloat16", "activation_dtype",
              "bfloat16 activations need compute_dtype: bfloat16 (float32 matmuls would round their outputs)")
        for key, value in _DEFAULTS[self.kind].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        enc = self.encoder.out_size(self.image.size)
        check(enc >= 1, "encoder.kernels", f"the conv stack shrinks a {self.image.size}px image to nothing")
        dec = self.decoder.out_size()
        check(dec == self.image.size, "decoder.kernels",
              f"transposed convs produce {dec}px images but image.size is {self.image.size}")

    @property
    def embed_dim(self) -> int:
        return self.encoder.channels[-1] * self.encoder.out_size(self.image.size) ** 2

    @property
    def deter_dim(self) -> int:
        return self.rssm.deter if self.kind == "rssm" else self.tssm.d_model

    @property
    def stoch_dim(self) -> int:
        return self.rssm.stoch if self.kind == "rssm" else self.tssm.stoch_flat

    @property
    def feature_dim(self) -> int:
        return self.deter_dim + self.stoch_dim


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss weights. Every term is a mean over (batch, time step); image terms are summed over a step's pixels."""

    kl_scale: float = 1.0  # weight of the balanced, free-nats-clipped KL term
    kl_balance: float = 0.8  # fraction of the KL gradient that trains the prior
    free_nats: float = 1.0  # applied to the batch-mean KL (each balancing side separately)
    image_scale: float = 1.0  # weight of the image reconstruction term
    reward_scale: float = 1.0  # weight of the reward term
    # weight of the same reward term on the prior states (the planner's), trained through the prior; 0 = off
    prior_reward_scale: float = 0.0
    overshooting_distance: int = 1  # RSSM latent overshooting; 1 = off
    overshooting_scale: float = 0.1  # weight of the overshooting KL term (overshooting_distance >= 2)
    overshooting_warmup: int = 0  # steps over which the overshooting KL ramps up linearly

    def __post_init__(self):
        check(0.0 <= self.kl_balance <= 1.0, "kl_balance", "must be in [0, 1]")
        check(self.free_nats >= 0.0, "free_nats", "must be >= 0")
        check(self.prior_reward_scale >= 0.0, "prior_reward_scale", "must be >= 0")
        check(self.overshooting_distance >= 1, "overshooting_distance", "must be >= 1")
        check(self.overshooting_warmup >= 0, "overshooting_warmup", "must be >= 0")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    name: Literal["adam", "adamw"] = "adamw"  # optax optimiser
    lr: float = 2e-4  # learning rate (the start of the decay when lr_end is set)
    lr_end: float | None = None  # linear decay from lr to lr_end over decay_steps, then constant
    decay_steps: int = 0  # applied updates of the linear decay (needed when lr_end is set)
    eps: float = 1e-5  # Adam epsilon
    weight_decay: float = 0.0  # AdamW decoupled weight decay (name: adamw only)
    grad_clip: float = 1000.0  # global-norm clipping; 0 = off

    def __post_init__(self):
        check(self.lr > 0, "lr", "must be positive")
        check(self.lr_end is None or self.lr_end > 0, "lr_end", "must be positive")
        check(self.decay_steps >= 0, "decay_steps", "must be >= 0")
        check(self.lr_end is None or self.decay_steps > 0, "decay_steps", "must be > 0 when lr_end is set")
        check(self.eps > 0, "eps", "must be positive")
        check(self.weight_decay >= 0, "weight_decay", "must be >= 0")
        check(self.name == "adamw" or self.weight_decay == 0, "weight_decay", "needs name: adamw")
        check(self.grad_clip >= 0, "grad_clip", "must be >= 0")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    batch: int = 50  # sequences per update (split over the devices; divisible by their number when streamed)
    seq_len: int = 50  # steps per sampled window; a window may run on into the next episodes
    augment: bool = True  # trajectory-level 90-degree rotations and flips
    split: str = "train"  # dataset split trained on: train, val, eval or all
    in_memory: Literal["auto", "always", "never"] = "auto"  # device-resident dataset vs host streaming
    device_fraction: float = 0.5  # 'auto' keeps the dataset on device when it needs less than this share
    prefetch: int = 2  # batches prepared ahead by the host thread when the dataset is streamed from host
    stream: Literal["auto", "memory", "lazy"] = "auto"  # split loaded into host memory, or read from zarr per window
    host_fraction: float = 0.5  # 'auto' loads the split when it needs less than this share of host memory

    def __post_init__(self):
        check(self.batch >= 1, "batch", "must be >= 1")
        check(self.seq_len >= 2, "seq_len", "must be >= 2")
        check(0 < self.device_fraction <= 1, "device_fraction", "must be in (0, 1]")
        check(self.prefetch >= 1, "prefetch", "must be >= 1")
        check(self.stream != "lazy" or self.in_memory != "always", "stream",
              "'lazy' cannot be combined with in_memory: always (a device-resident dataset is loaded first)")
        check(0 < self.host_fraction <= 1, "host_fraction", "must be in (0, 1]")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 50_000  # total updates (worldmodel train --steps overrides it)
    seed: int = 0  # parameter init, batch sampling and loss keys; a resumed run must keep it
    log_every: int = 100  # updates between metrics.jsonl lines
    ckpt_every: int = 5_000  # updates between checkpoints (the last update is always saved)
    keep: int = 3  # checkpoints kept in the run directory
    max_nonfinite: int = 20  # consecutive skipped updates before training stops
    tensorboard: bool = False  # also log the metrics to RUN/tb for TensorBoard (the tensorboard extra)

    def __post_init__(self):
        check(self.steps >= 1, "steps", "must be >= 1")
        check(self.log_every >= 1, "log_every", "must be >= 1")
        check(self.ckpt_every >= 1, "ckpt_every", "must be >= 1")
        check(self.keep >= 1, "keep", "must be >= 1")
        check(self.max_nonfinite >= 1, "max_nonfinite", "must be >= 1")


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    model: ModelConfig = ModelConfig()  # the architecture
    loss: LossConfig = LossConfig()  # loss weights
    optim: OptimConfig = OptimConfig()  # optimiser and learning-rate schedule
    data: DataConfig = DataConfig()  # training batches
    train: TrainConfig = TrainConfig()  # the training loop: updates, seed, logging, checkpoints

    def __post_init__(self):
        check(self.model.kind == "rssm" or self.loss.overshooting_distance == 1, "loss.overshooting_distance",
              "latent overshooting is implemented for the RSSM only")


def _with_kind_defaults(data: dict) -> dict:
    """Merge partial ``model.encoder/decoder/reward`` sections over the defaults of ``model.kind``."""
    model = data.get("model")
    if not isinstance(model, dict):
        return data
    kind = model.get("kind", ModelConfig.kind)
    if kind not in _DEFAULTS:
        return data  # from_dict reports the bad kind
    model = dict(model)
    for key, default in _DEFAULTS[kind].items():
        section = model.get(key)
        if isinstance(section, dict):
            model[key] = {**to_dict(default), **section}
    return {**data, "model": model}


def config_from_dict(data: dict) -> WorldModelConfig:
    """Build a config from plain data (YAML / JSON), kind-specific defaults filled in."""
    if not isinstance(data, dict):
        raise ConfigError("config: the top level must be a mapping")
    return from_dict(WorldModelConfig, _with_kind_defaults(data))


def load_config(path: str | Path | None = None, overrides=()) -> WorldModelConfig:
    """Load a world-model config from YAML, then apply ``a.b=value`` overrides."""
    return config_from_dict(apply_overrides(read_yaml(path), list(overrides)))


__all__ = [
    "ACTION_DIM", "FIELDS", "ConfigError", "DataConfig", "DecoderConfig", "EncoderConfig", "ImageConfig",
    "LossConfig", "ModelConfig", "OptimConfig", "RSSMConfig", "RewardConfig", "TSSMConfig", "TrainConfig",
    "WorldModelConfig", "config_from_dict", "load_config", "to_dict",
]
