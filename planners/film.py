"""The cloth and jaw poses of chosen eval episodes, recorded while they run live, so their videos need no
re-simulation (a replay re-executes the whole eval batch: the cost of the eval itself).

Recording goes through ``env.step_with_frames``, which runs the same ``step`` and copies the poses out of it,
so a filmed run gives the same record as an unfilmed one.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np


class Poses(NamedTuple):
    """One episode's poses: ``start``/``end`` stills and ``steps[t]`` = the frames of action t; each pose is
    (positions (1, N, 3), tip (1, 3), gap (1,)); ``params`` the env's parameters (1-env slices) for rendering."""

    params: dict
    start: tuple
    steps: list
    end: tuple


def poses_of(state, envs: list[int]) -> tuple:
    """The (positions, tip, gap) of the batch ``state``'s envs ``envs``, as NumPy arrays."""
    return (np.asarray(state.x)[envs], np.asarray(state.info["gripper_tip"])[envs],
            np.asarray(state.info["gripper_gap"])[envs])


class Film:
    """Records the poses of ``episodes`` (env indices of the eval batch) every ``every`` control steps."""

    def __init__(self, episodes, every: int):
        self.episodes, self.every = tuple(int(e) for e in episodes), int(every)

    def start(self, state) -> None:
        n = state.x.shape[0]
        self.idx = [e for e in self.episodes if 0 <= e < n]  # an out-of-range one is reported by the video step
        self.params = {k: np.asarray(v)[self.idx] for k, v in state.params.items()}
        self.stills = [poses_of(state, self.idx)] * 2  # the start, and the end so far
        self.frames: list[tuple] = []
        self.actions: list[np.ndarray] = []

    def step(self, env, state, actions):
        if not self.idx:
            return env.step(state, actions)
        new, r = env.step_with_frames(state, actions, every=self.every, envs=self.idx)
        self.frames.append((r["positions"], r["tip"], r["gap"]))
        self.actions.append(np.asarray(actions)[self.idx])
        self.stills[1] = poses_of(new, self.idx)
        return new

    def save(self, path: Path) -> None:
        if not (self.idx and self.frames):
            return
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp, episodes=np.asarray(self.idx), every=self.every, actions=np.stack(self.actions, 1),
            count=np.asarray([len(f[0]) for f in self.frames]),
            x=np.concatenate([f[0] for f in self.frames]), tip=np.concatenate([f[1] for f in self.frames]),
            gap=np.concatenate([f[2] for f in self.frames]),
            **{f"still_{k}": np.stack([s[i] for s in self.stills]) for i, k in enumerate(("x", "tip", "gap"))},
            **{f"param_{k}": v for k, v in self.params.items()})
        tmp.replace(path)


def load(path: Path, episode: int, actions: np.ndarray, every: int) -> Poses | None:
    """The filmed poses of ``episode``, or None when ``path`` holds no film of it that matches the record's
    ``actions`` (E, T, 4) and the video's ``every`` (then the episode must be replayed)."""
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        eps = z["episodes"].tolist()
        if episode not in eps or int(z["every"]) != every:
            return None
        i = eps.index(episode)
        if not np.array_equal(z["actions"][i], actions[episode]):
            return None  # the record was produced again without filming
        one = slice(i, i + 1)
        ends = np.cumsum(z["count"])
        x, tip, gap = z["x"][:, one], z["tip"][:, one], z["gap"][:, one]
        steps = [[(x[f], tip[f], gap[f]) for f in range(a, b)] for a, b in zip(ends - z["count"], ends)]
        still = [(z["still_x"][k, one], z["still_tip"][k, one], z["still_gap"][k, one]) for k in (0, 1)]
        params = {k[len("param_"):]: z[k][one] for k in z.files if k.startswith("param_")}
    return Poses(params, still[0], steps, still[1])
