"""``datagen info``: dataset summary (counts, policy and garment mix, NC distribution, size) and contact sheet."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen import store


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {}
    q = np.quantile(x, [0.0, 0.25, 0.5, 0.75, 1.0])
    return {"mean": float(x.mean()), "std": float(x.std()), "min": float(q[0]), "p25": float(q[1]),
            "median": float(q[2]), "p75": float(q[3]), "max": float(q[4])}


def summarize(ds: store.Dataset) -> dict:
    """Plain-data summary of a dataset snapshot (reads only the small per-step fields)."""
    d = ds.load(["nc", "policy", "garment", "success"])
    policy_counts = np.bincount(d["policy"].ravel().astype(np.int64), minlength=len(ds.policies))
    garment_counts = np.bincount(d["garment"].astype(np.int64), minlength=len(ds.garments))
    n_actions = max(int(policy_counts.sum()), 1)
    nc = d["nc"]
    return {
        "path": str(ds.path),
        "episodes": ds.num_episodes,
        "target_episodes": int(ds.config["episodes"]),
        "transitions": ds.num_transitions,
        "segments": len(ds.segments),
        "observations_per_episode": int(ds.config["episode_steps"]) + 1,
        "image_size": int(ds.config["image_size"]),
        "policy_mix": {p: float(c) / n_actions for p, c in zip(ds.policies, policy_counts) if c},
        "garment_mix": {g: int(c) for g, c in zip(ds.garments, garment_counts) if c},
        "nc_initial": _stats(nc[:, 0]) if len(nc) else {},
        "nc_final": _stats(nc[:, -1]) if len(nc) else {},
        "nc_max": _stats(nc.max(axis=1)) if len(nc) else {},
        "success_final": float(d["success"][:, -1].mean()) if len(nc) else 0.0,
        "success_ever": float(d["success"].any(axis=1).mean()) if len(nc) else 0.0,
        "bytes": store.dataset_bytes(ds.path),
    }


def format_summary(s: dict) -> str:
    def stats(name):
        st = s[name]
        return (f"mean {st['mean']:.3f} ± {st['std']:.3f}, min {st['min']:.3f}, median {st['median']:.3f}, "
                f"max {st['max']:.3f}") if st else "-"

    per_transition = s["bytes"] / max(s["transitions"], 1)
    lines = [
        f"dataset     {s['path']}",
        f"episodes    {s['episodes']} of {s['target_episodes']} in {s['segments']} segments "
        f"({s['observations_per_episode']} observations of {s['image_size']}x{s['image_size']} each)",
        f"transitions {s['transitions']}",
        f"size        {s['bytes'] / 1e6:.1f} MB on disk"
        + (f" ({per_transition / 1e3:.1f} kB per transition)" if s["transitions"] else ""),
        "policies    " + ", ".join(f"{p} {f:.1%}" for p, f in s["policy_mix"].items()) + "  (share of actions)",
        "garments    " + ", ".join(f"{g} {c}" for g, c in s["garment_mix"].items()) + "  (episodes)",
        f"NC initial  {stats('nc_initial')}",
        f"NC final    {stats('nc_final')}",
        f"NC max      {stats('nc_max')}",
        f"success     {s['success_final']:.1%} at the last step, {s['success_ever']:.1%} at some step",
    ]
    return "\n".join(lines)


def _pixel(a: float, size: int) -> int:
    """Normalised image coordinate -> pixel index (REFERENCE §3), clipped to the image."""
    return int(np.clip(int((a + 1.0) * size / 2.0), 0, size - 1))


def contact_sheet(ds: store.Dataset, png: str | Path, *, episodes: int = 6, frames: int = 8, scale: int = 2,
                  seed: int = 0) -> Path:
    """Write a PNG: one row per sampled episode, ``frames`` observations each, with the pick→place arrow
    of the action taken at that observation (green dot = pick, red arrow head = place) and its NC."""
    import cv2

    if ds.num_episodes == 0:
        raise store.DatasetError(f"{ds.path}: no committed episodes to draw")
    rng = np.random.default_rng(seed)
    picks = np.sort(rng.choice(ds.num_episodes, size=min(episodes, ds.num_episodes), replace=False))
    d = ds.load(["rgb", "action", "nc"], picks)
    T = d["rgb"].shape[1]
    steps = np.unique(np.linspace(0, T - 1, min(frames, T)).round().astype(int))
    size = d["rgb"].shape[2] * scale
    label_h, pad = 14, 2
    rows = []
    for e, ep in enumerate(picks):
        info = ds.episode_info(int(ep))
        tiles = []
        for t in steps:
            img = cv2.resize(d["rgb"][e, t], (size, size), interpolation=cv2.INTER_NEAREST)
            img = np.ascontiguousarray(img[..., ::-1])  # cv2 draws in BGR
            if t < T - 1:
                px, py, qx, qy = d["action"][e, t]
                p = (_pixel(px, size), _pixel(py, size))
                q = (_pixel(qx, size), _pixel(qy, size))
                cv2.arrowedLine(img, p, q, (255, 255, 255), 3, cv2.LINE_AA, tipLength=0.25)  # halo
                cv2.arrowedLine(img, p, q, (0, 0, 255), 1, cv2.LINE_AA, tipLength=0.25)
                cv2.circle(img, p, 3, (0, 255, 0), -1, cv2.LINE_AA)
            tile = np.full((size + label_h, size, 3), 255, np.uint8)
            tile[label_h:] = img
            cv2.putText(tile, f"t{t} {d['nc'][e, t]:.2f}", (1, label_h - 3), cv2.FONT_HERSHEY_PLAIN, 0.8,
                        (0, 0, 0), 1, cv2.LINE_AA)
            tiles.append(np.pad(tile, ((pad, pad), (pad, pad), (0, 0)), constant_values=255))
        row = np.concatenate(tiles, axis=1)
        head = np.full((label_h + 2, row.shape[1], 3), 255, np.uint8)
        names, counts = np.unique(info.policies, return_counts=True)
        main = names[np.argmax(counts)] if len(names) else "-"
        cv2.putText(head, f"episode {info.episode}  {info.garment}  mostly {main}", (3, label_h - 1),
                    cv2.FONT_HERSHEY_PLAIN, 0.9, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([head, row], axis=0))
    sheet = np.concatenate(rows, axis=0)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(png), sheet):
        raise OSError(f"could not write {png}")
    return png
