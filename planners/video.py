"""Episode videos from evaluation records: the episode is re-executed from its initial key and recorded actions.

The whole eval batch is re-executed (the same batch size as the eval: XLA may round a batch of another size
differently, and cloth contact amplifies one ulp), which is bit-identical on the CPU; on a GPU,
self-collision's atomics may make a replay drift slightly, so the caption shows the recorded NC and a warning is
printed when the replay's final NC differs by more than 0.01.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from planners.config import EvalConfig
from planners.evalset import env_for, set_keys
from simcloth import video


def _panel(img: np.ndarray, size: int, text: str) -> np.ndarray:
    return video.caption(cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST), text)


def episode_frames(cfg: EvalConfig, envs: tuple, evalset: dict, rec: dict, episode: int, label: str,
                   log=print) -> np.ndarray:
    """(F, size, size or 2·size, 3) uint8 frames of one recorded episode.

    ``envs``: the eval set's env with one env per episode (a batch of another size may round differently) and
    one with a single env, which renders the episode (rendering is a pure function of the pose).
    """
    v = cfg.video
    env, view = envs
    state = env.reset(set_keys(evalset))
    actions, nc = rec["actions"], rec["nc"][episode]
    imagined = rec.get("imagined")
    params = {k: x[episode : episode + 1] for k, x in state.params.items()}
    frames = []

    def add(img, action, text, pred=None, pred_text=""):
        img = video.caption(video.draw_action(img, action) if action is not None else img, text)
        if imagined is not None:
            side = np.zeros((v.size, v.size, 3), np.uint8) if pred is None else _panel(pred, v.size, pred_text)
            img = np.concatenate([img, side], 1)
        frames.append(img)

    def still(s):
        tip, gap = s.info["gripper_tip"][episode : episode + 1], s.info["gripper_gap"][episode : episode + 1]
        return np.asarray(view.render_frame(params, s.x[episode : episode + 1], tip, gap, size=v.size,
                                           supersample=1))[0]

    for _ in range(v.fps // 2):
        add(still(state), None, f"{label}  start  NC {nc[0]:.2f}")
    for t in range(actions.shape[1]):
        a = actions[episode, t]
        new, r = env.step_with_frames(state, actions[:, t], every=v.every, envs=[episode])
        pred = None if imagined is None else imagined[episode, t]
        for f in range(len(r["positions"])):
            img = np.asarray(view.render_frame(params, r["positions"][f], r["tip"][f], r["gap"][f],
                                              size=v.size, supersample=1))[0]
            add(img, a, f"{label}  {t + 1}/{actions.shape[1]}  NC {nc[t]:.2f}", pred, "imagined next")
        state = new
    for _ in range(v.fps):
        add(still(state), None, f"{label}  done  NC {nc[-1]:.2f}")
    got = float(state.metrics["nc"][episode])
    if abs(got - nc[-1]) > 0.01:
        log(f"  note: replayed episode {episode} ends at NC {got:.3f}, recorded {nc[-1]:.3f} (non-deterministic "
            "device?)")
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
    files, envs = [], None
    for name in agents:
        path = out / "records" / set_name / f"{name}.npz"
        if not path.exists():
            raise FileNotFoundError(f"no record for agent {name!r} in set {set_name!r}: {path} (run planners eval)")
        with np.load(path, allow_pickle=False) as z:
            rec = {k: z[k] for k in z.files}
        for ep in (cfg.video.episodes if episodes is None else episodes):
            if not 0 <= ep < len(rec["nc"]):
                raise ValueError(f"episode {ep} is not in set {set_name!r} (0..{len(rec['nc']) - 1})")
            mp4 = out / "videos" / f"{name}-{set_name}-ep{ep}.mp4"
            if not (reuse and mp4.exists() and mp4.stat().st_mtime >= path.stat().st_mtime):
                envs = envs or (env_for(cfg, si, len(evalset["keys"])), env_for(cfg, si, 1))  # built once: compiles
                frames = episode_frames(cfg, envs, evalset, rec, ep, name, log=log)
                video.write_mp4(mp4, frames, fps=cfg.video.fps)
            files.append(mp4)
    return files
