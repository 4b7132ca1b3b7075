"""Dataset-generation configuration: what to simulate, how many episodes, and how they are cut into segments.

A dataset of ``episodes`` episodes is cut into segments of ``episodes_per_segment`` episodes each (the last
may be shorter). Segment ``i`` holds episodes ``[i * S, min((i + 1) * S, episodes))`` and everything in it
is a function of ``(seed, i)`` alone, which is what makes resuming, sharding and Ray tasks possible.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any

import numpy as np

from clothwm.config import check

# Canonical policy names. The stored per-action ``policy`` field indexes this tuple (it is copied into the
# manifest), so the order is part of the format: append new names, never reorder.
POLICIES: tuple[str, ...] = (
    "random",
    "random_on_mask",
    "corner_biased",
    "oracle",
    "noisy_oracle",
    "oracle_sim2real_noise",
    "flatten_then_fold",
    "mixed",
)

# The towel policy mix of PlaNet-ClothPick's dataset (REFERENCE §3).
TOWEL_MIX: dict[str, float] = {
    "random": 0.1,
    "corner_biased": 0.2,
    "flatten_then_fold": 0.2,
    "oracle_sim2real_noise": 0.2,
    "noisy_oracle": 0.2,
    "mixed": 0.1,
}

_SUM_TOL = 1e-4
_INT8_MAX = 127


def _check_ratios(ratios: dict[str, float], key: str) -> None:
    for name, r in ratios.items():
        check(math.isfinite(r) and r >= 0.0, f"{key}.{name}", f"must be a finite number >= 0, got {r}")
    total = sum(ratios.values())
    check(abs(total - 1.0) <= _SUM_TOL, key, f"ratios must sum to 1, they sum to {total:.6g}")


@dataclasses.dataclass(frozen=True)
class GarmentConfig:
    """One garment kind of the mix (a simcloth template name) and its share of the episodes."""

    kind: str  # simcloth garment template name: towel, rect, tshirt, longsleeve, trousers, dress
    weight: float = 1.0  # share of the episodes drawn with this kind; the weights of `garments` must sum to 1

    def __post_init__(self):
        check(re.fullmatch(r"[a-z][a-z0-9_]*", self.kind) is not None, "kind",
              f"must be a lower-case template name such as 'towel', got {self.kind!r}")
        check(math.isfinite(self.weight) and self.weight >= 0.0, "weight",
              f"must be a finite number >= 0, got {self.weight}")


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Which scripted policies collect the data, in what proportion of episodes, and their noise.

    The noise parameters are handed to simcloth's policies by the episode producer; they are in normalised
    image units (the action space spans [-1, 1]).
    """

    # policy name -> share of episodes (sums to 1); the default is PlaNet-ClothPick's towel mix
    mix: dict[str, float] = dataclasses.field(default_factory=lambda: dict(TOWEL_MIX))
    oracle_stop_nc: float = 0.99  # the oracle stops acting once NC reaches this
    noisy_oracle_std: float = 0.1  # Gaussian std added to the oracle's pick and place (noisy_oracle)
    sim2real_std: float = 0.03  # pick/place jitter emulating camera-to-robot error (oracle_sim2real_noise)
    fold_start_nc: float = 0.95  # flatten_then_fold switches from flattening to random folds at this NC

    def __post_init__(self):
        check(len(self.mix) > 0, "mix", "needs at least one policy")
        for name in self.mix:
            check(name in POLICIES, f"mix.{name}", f"unknown policy (known: {', '.join(POLICIES)})")
        _check_ratios(self.mix, "mix")
        check(0.0 < self.oracle_stop_nc <= 1.0, "oracle_stop_nc", f"must be in (0, 1], got {self.oracle_stop_nc}")
        check(0.0 < self.fold_start_nc <= 1.0, "fold_start_nc", f"must be in (0, 1], got {self.fold_start_nc}")
        for name in ("noisy_oracle_std", "sim2real_std"):
            v = getattr(self, name)
            check(math.isfinite(v) and 0.0 <= v <= 2.0, name, f"must be in [0, 2], got {v}")


@dataclasses.dataclass(frozen=True)
class DatagenConfig:
    """A whole dataset: seed, size, segmentation, episode shape, garment and policy mixes, simulator overrides."""

    seed: int = 0  # dataset seed; episode j is drawn from (seed, j) alone
    episodes: int = 4  # episodes in the dataset
    episodes_per_segment: int = 2  # episodes per stored segment (the unit of resuming, sharding and Ray tasks)
    episode_steps: int = 20  # actions per episode; observations = episode_steps + 1
    image_size: int = 64  # observation side in pixels (simcloth.make_env image_size)
    garments: tuple[GarmentConfig, ...] = (GarmentConfig("towel"),)  # garment kinds and their shares
    policy: PolicyConfig = PolicyConfig()  # scripted policy mix and noise
    flat_fraction: float = 0.1  # share of episodes that start from the flat cloth instead of a crumpled one
    store_particles: bool = False  # also store (T, N, 3) particle positions (needed by planners' replay mode)
    compression_level: int = 3  # zstd level of every stored chunk
    sim: dict[str, Any] = dataclasses.field(default_factory=dict)  # simcloth.make_env overrides, checked there

    def __post_init__(self):
        check(0 <= self.seed < 2**63, "seed", f"must be in [0, 2**63), got {self.seed}")
        check(self.episodes >= 1, "episodes", f"must be >= 1, got {self.episodes}")
        check(self.episodes_per_segment >= 1, "episodes_per_segment", f"must be >= 1, got {self.episodes_per_segment}")
        check(1 <= self.episode_steps <= 10_000, "episode_steps", f"must be in [1, 10000], got {self.episode_steps}")
        check(8 <= self.image_size <= 1024, "image_size", f"must be in [8, 1024], got {self.image_size}")
        check(len(self.garments) >= 1, "garments", "needs at least one garment kind")
        check(len(self.garments) <= _INT8_MAX, "garments", f"at most {_INT8_MAX} kinds (stored as int8)")
        kinds = [g.kind for g in self.garments]
        dup = sorted({k for k in kinds if kinds.count(k) > 1})
        check(not dup, "garments", f"kind listed twice: {', '.join(dup)}")
        total = sum(g.weight for g in self.garments)
        check(abs(total - 1.0) <= _SUM_TOL, "garments", f"weights must sum to 1, they sum to {total:.6g}")
        check(0.0 <= self.flat_fraction <= 1.0, "flat_fraction", f"must be in [0, 1], got {self.flat_fraction}")
        check(1 <= self.compression_level <= 22, "compression_level",
              f"must be a zstd level in [1, 22], got {self.compression_level}")
        check(all(isinstance(k, str) for k in self.sim), "sim", "keys must be strings")

    # --- derived quantities shared by the runner, the producer and the tests ---------------------------

    @property
    def observations(self) -> int:
        """Observations per episode (T = episode_steps + 1)."""
        return self.episode_steps + 1

    @property
    def num_segments(self) -> int:
        return -(-self.episodes // self.episodes_per_segment)

    @property
    def garment_kinds(self) -> tuple[str, ...]:
        return tuple(g.kind for g in self.garments)

    def segment_range(self, index: int) -> range:
        """Global episode numbers held by segment ``index``."""
        if not 0 <= index < self.num_segments:
            raise IndexError(f"segment {index} out of range [0, {self.num_segments})")
        start = index * self.episodes_per_segment
        return range(start, min(start + self.episodes_per_segment, self.episodes))

    def episode_seed(self, episode: int) -> int:
        """Seed of global episode ``episode``: a function of (seed, episode) only, in [0, 2**63)."""
        words = np.random.SeedSequence([self.seed, episode]).generate_state(1, np.uint64)
        return int(words[0] & np.uint64(2**63 - 1))

    def episode_seeds(self, index: int) -> np.ndarray:
        """int64 seeds of the episodes of segment ``index``; producers should draw each episode from its own."""
        return np.array([self.episode_seed(j) for j in self.segment_range(index)], np.int64)
