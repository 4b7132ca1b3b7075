"""Evaluation configuration (``configs/eval/*.yaml``): the garment, the fixed eval sets, the planner, videos."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from clothwm.config import check, load
from planners.cem import CEMConfig


@dataclasses.dataclass(frozen=True)
class EvalSetConfig:
    """A fixed set of seeded crumpled initial states, chosen from ``candidates`` seeded resets by initial NC.

    ``spread``: evenly spaced ranks of initial NC (every difficulty tier represented); ``hardest``: the lowest
    initial NC (LaGarNet's hard trials).
    """

    name: str = "main"  # names the set's outputs (evalset-NAME.json, records/NAME/); unique per config
    garment: str | None = None  # None: the config's garment
    episodes: int = 40  # initial states (episodes per agent) in the set
    candidates: int = 120  # seeded crumpled resets the set is chosen from
    select: Literal["spread", "hardest"] = "spread"  # spread: evenly spaced initial-NC ranks; hardest: lowest NC

    def __post_init__(self):
        check(self.episodes >= 1, "episodes", "must be >= 1")
        check(self.candidates >= self.episodes, "candidates", f"must be >= episodes ({self.episodes})")
        check(self.name.replace("-", "").replace("_", "").isalnum(), "name", "letters, digits, - and _ only")


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    episodes: tuple[int, ...] = (0,)  # indices into the first eval set; one mp4 per agent and episode
    size: int = 256  # frame size of the real episode (the imagined panel is scaled to match)
    fps: int = 12  # frame rate of the mp4 (the start is held fps / 2 frames, the end fps frames)
    every: int = 4  # record the cloth every N control steps of the gripper

    def __post_init__(self):
        check(self.size >= 32, "size", "must be >= 32")
        check(self.fps >= 1 and self.every >= 1, "fps", "fps and every must be >= 1")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    garment: str = "towel"  # simcloth garment of every eval set that names none
    seed: int = 0  # seeds the eval sets' candidate resets and the agents' random keys
    steps: int = 20  # actions per episode
    tiers: tuple[float, ...] = (0.45, 0.65)  # initial-NC boundaries: hard < 0.45 <= medium < 0.65 <= easy
    sets: tuple[EvalSetConfig, ...] = (EvalSetConfig(),)  # eval sets every agent runs on; [{}] = one default set
    sim: dict[str, Any] = dataclasses.field(default_factory=dict)  # simcloth.make_env overrides
    cem: CEMConfig = CEMConfig()  # the planner of the world-model MPC agents
    # Precision the MPC agents plan in; "checkpoint" = the model's own compute_dtype. bfloat16 halves CPU planning
    # time (docs/planners.md).
    compute_dtype: Literal["checkpoint", "float32", "bfloat16"] = "checkpoint"
    # What their dense layers hand on (model.activation_dtype; "checkpoint": the model's own). bfloat16, with
    # compute_dtype bfloat16, is a GPU setting: the TSSM CEM 6 % faster on an H200 (docs/planners.md).
    activation_dtype: Literal["checkpoint", "float32", "bfloat16"] = "checkpoint"
    video: VideoConfig = VideoConfig()  # which episodes are rendered as videos, and how

    def __post_init__(self):
        check(self.steps >= 1, "steps", "must be >= 1")
        check(len(self.sets) >= 1, "sets", "needs at least one eval set")
        names = [s.name for s in self.sets]
        check(len(set(names)) == len(names), "sets", f"names must be unique, got {names}")
        check(list(self.tiers) == sorted(self.tiers), "tiers", "boundaries must be increasing")
        check(all(isinstance(k, str) for k in self.sim), "sim", "keys must be strings")

    @property
    def precision(self) -> dict[str, str]:
        """The model-config overrides the MPC agents plan with (none for "checkpoint")."""
        return {k: v for k in ("compute_dtype", "activation_dtype") if (v := getattr(self, k)) != "checkpoint"}


TIER_NAMES = ("hard", "medium", "easy")


def tier_names(tiers: tuple[float, ...]) -> list[str]:
    """Names of the initial-NC tiers that the boundaries ``tiers`` (an EvalConfig's) make."""
    n = len(tiers) + 1
    return list(TIER_NAMES) if n == 3 else [f"tier{i}" for i in range(n)]


def load_config(path=None, overrides=()) -> EvalConfig:
    return load(EvalConfig, path, overrides)
