"""Offline evaluation: the dissertation's Tables 5.3 / 5.4, a rollout figure and training curves.

Definitions (per held-out episode, every step that has a target):

* posterior: decode / reward of q(z_t | o_<=t) compared with o_t / r_t;
* prior-k (k = 1, 2, 3): observe o_0..o_{c-1}, imagine k steps with the recorded actions, compare the k-th
  imagined state with o_{c+k-1} / r_{c+k-1}; every cut c = 1 .. T-k counts once.
* image MSE: mean over pixels and channels of the squared error of images mapped to [0, 1], reported x 100;
* SSIM: :mod:`worldmodel.ssim` on [0, 1] images, reported x 100 (both as the dissertation's tables show them);
* reward MSE: squared error of the predicted reward mean, on the reward's own scale (steps with a reward).

Every state is the distribution's mode (no sampling). Prefixes are evaluated in one fixed-shape batch by
placing each prefix at the end of a window behind a blank episode: both models isolate episodes, so this
equals observing the prefix alone (tested).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from worldmodel import data as wdata
from worldmodel.checkpoint import load_model
from worldmodel.ssim import ssim

HORIZON = 3


def _episode_batch(episodes, image):
    """Model-aligned (E, T, ...) arrays for whole episodes."""
    steps = wdata.to_steps(episodes, image)
    E = episodes["action"].shape[0]
    T = episodes["action"].shape[1] + 1
    b = wdata.to_batch(steps, image)
    return jax.tree.map(lambda x: x.reshape((E, T) + x.shape[1:]), b)


def make_scorer(model, horizon: int = HORIZON):
    """Jitted per-episode scores: squared errors and SSIM for posterior and prior-1..horizon."""

    def score(images, targets, actions, rewards):  # one episode: (T, ...)
        T = images.shape[0]
        first = jnp.zeros((1, T), bool).at[0, 0].set(True)
        post, _ = model.observe(images[None], actions[None], first)
        rec = model.decode(post)[0]
        out = {"post": _img_scores(rec, targets) + (_rew_err(model.reward(post)[0], rewards, jnp.arange(T) > 0),)}
        # prefix of length c at the end of a T-step window, behind a blank episode
        cuts = jnp.arange(1, T)
        shift = T - cuts  # where the prefix starts in its window
        idx = jnp.arange(T)[None, :] - shift[:, None]  # (C, T) source step, < 0 = blank
        valid_src = idx >= 0
        src = jnp.clip(idx, 0, T - 1)
        win_img = jnp.where(valid_src[..., None, None, None], images[src], 0.0)
        win_act = jnp.where(valid_src[..., None], actions[src], 0.0)
        win_first = (idx == 0) | (jnp.arange(T)[None, :] == 0)
        _, ctx = model.observe(win_img, win_act, win_first)
        tgt_idx = jnp.clip(cuts[:, None] + jnp.arange(horizon)[None, :], 0, T - 1)  # (C, K)
        fut = actions[tgt_idx]
        prior = model.imagine(ctx, fut, None)
        pred = model.decode(prior)  # (C, K, H, W, C)
        has = (cuts[:, None] + jnp.arange(horizon)[None, :]) < T
        for k in range(horizon):
            mse, ss = _img_scores(pred[:, k], targets[tgt_idx[:, k]])
            rerr = _rew_err(model.reward(prior)[:, k], rewards[tgt_idx[:, k]], has[:, k])
            out[f"prior{k + 1}"] = (jnp.where(has[:, k], mse, jnp.nan), jnp.where(has[:, k], ss, jnp.nan), rerr)
        return out

    return jax.jit(score)


def _img_scores(pred, target):
    p = jnp.clip(pred + 0.5, 0.0, 1.0)
    t = target + 0.5
    return jnp.mean((p - t) ** 2, axis=(-3, -2, -1)), ssim(p, t)


def _rew_err(pred, target, valid):
    return jnp.where(valid, (pred - target) ** 2, jnp.nan)


def evaluate_model(model, cfg, episodes, horizon: int = HORIZON) -> dict:
    """Table 5.3 / 5.4 numbers for one model on episode arrays."""
    batch = _episode_batch(episodes, cfg.model.image)
    scorer = make_scorer(model, horizon)
    acc: dict[str, list] = {}
    for e in range(batch["images"].shape[0]):
        res = jax.device_get(scorer(batch["images"][e], batch["targets"][e], batch["actions"][e],
                                    batch["rewards"][e]))
        for name, (mse, ss, rerr) in res.items():
            acc.setdefault(name, []).append((np.ravel(mse), np.ravel(ss), np.ravel(rerr)))
    row = {}
    for name, parts in acc.items():
        mse = np.concatenate([p[0] for p in parts])
        ss = np.concatenate([p[1] for p in parts])
        rerr = np.concatenate([p[2] for p in parts])
        row[name] = {"mse": 100 * float(np.nanmean(mse)), "ssim": 100 * float(np.nanmean(ss)),
                     "reward_mse": float(np.nanmean(rerr)), "count": int(np.sum(~np.isnan(mse)))}
    return row


def tables_markdown(rows: dict[str, dict]) -> str:
    cols = ["post"] + [f"prior{k}" for k in range(1, HORIZON + 1)]
    names = {"post": "Posterior", **{f"prior{k}": f"Prior{k}" for k in range(1, HORIZON + 1)}}
    out = ["Table 5.3: image MSE (x100, [0,1] images) and SSIM (x100)", "",
           "| model | " + " | ".join(f"{names[c]} MSE ↓ | {names[c]} SSIM ↑" for c in cols) + " |",
           "|---|" + "---|---|" * len(cols)]
    for model, row in rows.items():
        out.append(f"| {model} | " + " | ".join(f"{row[c]['mse']:.2f} | {row[c]['ssim']:.2f}" for c in cols) + " |")
    out += ["", "Table 5.4: reward MSE", "", "| model | " + " | ".join(names[c] for c in cols) + " |",
            "|---|" + "---|" * len(cols)]
    for model, row in rows.items():
        out.append(f"| {model} | " + " | ".join(f"{row[c]['reward_mse']:.4f}" for c in cols) + " |")
    return "\n".join(out) + "\n"


def _show(ax, img):
    img = np.clip(np.asarray(img) + 0.5, 0, 1)
    ax.imshow(img[..., :3] if img.shape[-1] >= 3 else img[..., 0], cmap=None if img.shape[-1] >= 3 else "gray",
              vmin=0, vmax=1)
    ax.set_xticks([])
    ax.set_yticks([])


def _reconstruct_and_imagine(model, cut: int):
    """One jitted program (op by op, each small op would compile on its own): an episode's posterior
    reconstructions, and the images imagined from ``cut`` with the recorded actions."""
    def run(images, actions, is_first):
        post, _ = model.observe(images, actions, is_first)
        _, ctx = model.observe(images[:, :cut], actions[:, :cut], is_first[:, :cut])
        return model.decode(post)[0], model.decode(model.imagine(ctx, actions[:, cut:cut + HORIZON], None))[0]

    return jax.jit(run)


def rollout_figure(models: dict, episodes_by_model: dict, path, episode: int = 0, cut: int = 3):
    """Figure 6.1-like PNG: ground truth (pick -> place arrows), then per model 3 posterior + 3 prior columns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(models)
    first_cfg = models[names[0]][1]
    gt = _episode_batch(jax.tree.map(lambda x: x[episode:episode + 1], episodes_by_model[names[0]]),
                        first_cfg.model.image)
    T = gt["images"].shape[1]
    cut = int(np.clip(cut, 3, T - HORIZON))
    steps = list(range(cut - 3, cut + HORIZON))
    fig, axes = plt.subplots(1 + len(names), len(steps), figsize=(1.6 * len(steps), 1.7 * (1 + len(names))),
                             squeeze=False)
    raw_actions = np.asarray(episodes_by_model[names[0]]["action"][episode])
    size = gt["targets"].shape[-2]
    for j, t in enumerate(steps):
        _show(axes[0, j], gt["targets"][0, t])
        axes[0, j].set_title(("post " if t < cut else "prior ") + f"t={t}", fontsize=7)
        if t < T - 1:
            a = (raw_actions[t] + 1) * size / 2 - 0.5
            axes[0, j].annotate("", xy=(a[2], a[3]), xytext=(a[0], a[1]),
                                arrowprops=dict(arrowstyle="->", color="red", lw=1.2))
    axes[0, 0].set_ylabel("ground truth", fontsize=7)
    for i, name in enumerate(names, start=1):
        model, cfg = models[name]
        b = _episode_batch(jax.tree.map(lambda x: x[episode:episode + 1], episodes_by_model[name]), cfg.model.image)
        rec, pri = _reconstruct_and_imagine(model, cut)(b["images"], b["actions"], b["is_first"])
        for j, t in enumerate(steps):
            _show(axes[i, j], rec[t] if t < cut else pri[t - cut])
        axes[i, 0].set_ylabel(name, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


CURVES = ["loss", "image_loss", "reward_loss", "kl_loss", "post_entropy", "prior_entropy"]


def curves_figure(runs: dict[str, Path], path):
    """Training curves (Figures 5.2 / 6.3): losses and entropies from each run's metrics.jsonl."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(12, 6))
    for name, run in runs.items():
        f = Path(run) / "metrics.jsonl"
        if not f.exists():
            continue
        recs = [json.loads(ln) for ln in f.read_text().splitlines() if ln.strip()]
        for ax, key in zip(axes.flat, CURVES):
            pts = [(r["step"], r[key]) for r in recs if key in r]
            if pts:
                ax.plot(*zip(*pts), label=name)
    for ax, key in zip(axes.flat, CURVES):
        ax.set_title(key)
        ax.set_xlabel("update")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _run_dir(path: Path) -> Path:
    path = Path(path)
    return path.parent.parent if path.name.isdigit() and path.parent.name == "checkpoints" else path


def evaluate_runs(checkpoints, data, out, split: str = "eval", episodes: int | None = None, names=None,
                  loader=None) -> dict:
    """Evaluate checkpoints on a held-out split; writes tables.json, tables.md, rollout.png, curves.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = names or [_run_dir(Path(c)).name for c in checkpoints]
    if len(names) != len(checkpoints):
        raise ValueError("--names needs one name per checkpoint")
    models, eps_by, rows = {}, {}, {}
    for name, path in zip(names, checkpoints):
        model, cfg, step = load_model(path)
        eps = loader(cfg) if loader is not None else wdata.load_dataset(data, split, cfg.model.image)
        if episodes is not None:
            eps = jax.tree.map(lambda x: x[:episodes], eps)
        models[name], eps_by[name] = (model, cfg), eps
        rows[name] = dict(evaluate_model(model, cfg, eps), step=step, checkpoint=str(path))
    (out / "tables.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "tables.md").write_text(tables_markdown(rows))
    rollout_figure(models, eps_by, out / "rollout.png")
    curves_figure({n: _run_dir(Path(c)) for n, c in zip(names, checkpoints)}, out / "curves.png")
    return rows
