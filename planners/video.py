"""Episode videos from evaluation records.

The poses come from the episode's film (recorded during the live eval, ``planners.film``) when there is one,
and are otherwise re-executed from the episode's initial key and recorded actions. A replay re-executes the
whole eval batch (the same batch size as the eval: XLA may round a batch of another size differently, and cloth
contact amplifies one ulp), which is bit-identical on the CPU; on a GPU, self-collision's atomics may make a
replay drift slightly, so the caption shows the recorded NC and a warning is printed when the replay's final NC
differs by more than 0.01.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from planners import film
from planners.config import EvalConfig
from planners.evalset import env_for, set_keys
from planners.report import load_record
from simcloth import video


def _panel(img: np.ndarray, size: int, text: str) -> np.ndarray:
    return video.caption(cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST), text)


def replay_poses(env, evalset: dict, rec: dict, episode: int, every: int, log=print) -> film.Poses:
    """The episode's poses by re-executing the eval batch (``env``: one env per episode) from its keys."""
    state = env.reset(set_keys(evalset))
    start, steps = film.poses_of(state, [episode]), []
    for t in range(rec["actions"].shape[1]):
        state, r = env.step_with_frames(state, rec["actions"][:, t], every=every, envs=[episode])
        steps.append([(r["positions"][f], r["tip"][f], r["gap"][f]) for f in range(len(r["positions"]))])
    got, want = float(state.metrics["nc"][episode]), float(rec["nc"][episode, -1])
    if abs(got - want) > 0.01:
        log(f"  note: replayed episode {episode} ends at NC {got:.3f}, recorded {want:.3f} (non-deterministic "
            "device?)")
    return film.Poses({k: np.asarray(x)[[episode]] for k, x in state.params.items()}, start, steps,
                      film.poses_of(state, [episode]))


def episode_frames(cfg: EvalConfig, view, poses: film.Poses, rec: dict, episode: int, label: str) -> np.ndarray:
    """(F, size, size or 2·size, 3) uint8 frames of one recorded episode, rendered by ``view`` (an env of the
    eval set's garment with a single env: rendering is a pure function of the pose)."""
    v = cfg.video
    actions, nc = rec["actions"], rec["nc"][episode]
    imagined = rec.get("imagined")
    frames = []

    def render(pose):
        x, tip, gap = pose
        return np.asarray(view.render_frame(poses.params, x, tip, gap, size=v.size, supersample=1))[0]

    def add(img, action, text, pred=None, pred_text=""):
        img = video.caption(video.draw_action(img, action) if action is not None else img, text)
        if imagined is not None:
            side = np.zeros((v.size, v.size, 3), np.uint8) if pred is None else _panel(pred, v.size, pred_text)
            img = np.concatenate([img, side], 1)
        frames.append(img)

    first = render(poses.start)
    for _ in range(v.fps // 2):
        add(first, None, f"{label}  start  NC {nc[0]:.2f}")
    for t, step in enumerate(poses.steps):
        pred = None if imagined is None else imagined[episode, t]
        for pose in step:
            add(render(pose), actions[episode, t], f"{label}  {t + 1}/{actions.shape[1]}  NC {nc[t]:.2f}", pred,
                "imagined next")
    last = render(poses.end)
    for _ in range(v.fps):
        add(last, None, f"{label}  done  NC {nc[-1]:.2f}")
    return np.stack(frames)


def render_videos(cfg: EvalConfig, out, agents: list[str], episodes=None, set_name: str | None = None,
                  reuse: bool = False, log=print) -> list[Path]:
    """One mp4 per agent and episode (``cfg.video.episodes`` of the first set by default) from the records;
    ``reuse`` keeps an mp4 that is newer than its record."""
    out = Path(out)
    set_name = set_name or cfg.sets[0].name
    names = [s.name for s in cfg.sets]
    if set_name not in names:
        raise ValueError(f"eval set {set_name!r} is not in the config (sets: {', '.join(names)})")
    si = names.index(set_name)
    evalset = json.loads((out / f"evalset-{set_name}.json").read_text())
    files, view, batch = [], None, None
    for name in agents:
        path = out / "records" / set_name / f"{name}.npz"
        if not path.exists():
            raise FileNotFoundError(f"no record for agent {name!r} in set {set_name!r}: {path} (run planners eval)")
        rec = load_record(path)
        for ep in (cfg.video.episodes if episodes is None else episodes):
            if not 0 <= ep < len(rec["nc"]):
                raise ValueError(f"episode {ep} is not in set {set_name!r} (0..{len(rec['nc']) - 1})")
            mp4 = out / "videos" / f"{name}-{set_name}-ep{ep}.mp4"
            if not (reuse and mp4.exists() and mp4.stat().st_mtime >= path.stat().st_mtime):
                view = view or env_for(cfg, si, 1)  # built once: compiles
                poses = film.load(path.with_suffix(".film.npz"), ep, rec["actions"], cfg.video.every)
                if poses is None:
                    batch = batch or env_for(cfg, si, len(evalset["keys"]))
                    poses = replay_poses(batch, evalset, rec, ep, cfg.video.every, log=log)
                video.write_mp4(mp4, episode_frames(cfg, view, poses, rec, ep, name), fps=cfg.video.fps)
            files.append(mp4)
    return files
