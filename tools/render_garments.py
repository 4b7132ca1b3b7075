"""Render every garment kind flat and crumpled with simcloth's own renderer, composed into one labelled PNG.

    python tools/render_garments.py --out docs/media                  # default meshes (minutes on a 2-core CPU)
    python tools/render_garments.py --out /tmp/m --spacing 0.025 --towel-resolution 32   # coarser, faster

Flat = the garment in its canonical rest pose (the goal pose, +y = the garment's up) drawn with
``env.render_frame``; crumpled = ``env.reset`` with ``init="crumpled"`` (lift-and-drop, then a random rotation and
placement) drawn with ``env.render``. Both are the full top-down observation camera view (+-0.62 m of table).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import jax
import numpy as np

import simcloth
from simcloth.garments import KINDS

LABEL_H = 22  # pixels of caption strip above each tile


def render_kind(kind: str, size: int, seed: int, garment_params: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """(flat rgb, crumpled rgb, info) for one garment kind."""
    env = simcloth.make_env(kind, num_envs=1, init="crumpled", garment_params=garment_params)
    state = env.reset(jax.random.key(seed))
    flat = env.render_frame(state.params, env.flat_positions(state.params), size=size)
    crumpled = env.render(state, size=size, gripper=False)
    info = {"particles": env.num_particles, "nc": float(state.metrics["nc"][0]),
            "thickness": float(env.thickness)}
    return np.asarray(flat[0]), np.asarray(crumpled[0]), info


def _tile(rgb: np.ndarray, text: str) -> np.ndarray:
    strip = np.full((LABEL_H, rgb.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, text, (4, LABEL_H - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([strip, rgb], axis=0)


def compose(rows: list[tuple[str, np.ndarray, np.ndarray, dict]]) -> np.ndarray:
    """Two tile rows (flat on top, crumpled below), one column per garment."""
    top = [_tile(f, f"{k}: flat ({i['particles']} particles)") for k, f, _, i in rows]
    bottom = [_tile(c, f"{k}: crumpled, NC {i['nc']:.2f}") for k, _, c, i in rows]
    gap = np.full((top[0].shape[0], 4, 3), 255, np.uint8)

    def join(tiles):
        return np.concatenate([x for t in tiles for x in (t, gap)][:-1], axis=1)

    return np.concatenate([join(top), np.full((4, join(top).shape[1], 3), 255, np.uint8), join(bottom)], axis=0)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="output folder (garments.png is written there)")
    p.add_argument("--size", type=int, default=256, help="pixels per tile side")
    p.add_argument("--seed", type=int, default=0, help="reset key of every garment's crumpled state")
    p.add_argument("--spacing", type=float, default=None, help="particle spacing (m) of rect and two-layer garments")
    p.add_argument("--towel-resolution", type=int, default=None, help="particles per towel side")
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    start = time.time()
    for kind in args.kinds:
        t0 = time.time()
        gp = {}
        if kind == "towel" and args.towel_resolution is not None:
            gp["resolution"] = args.towel_resolution
        if kind != "towel" and args.spacing is not None:
            gp["spacing"] = args.spacing
        flat, crumpled, info = render_kind(kind, args.size, args.seed, gp)
        rows.append((kind, flat, crumpled, info))
        print(f"{kind}: {info['particles']} particles, thickness {info['thickness'] * 1000:.2f} mm, "
              f"crumpled NC {info['nc']:.3f}, {time.time() - t0:.1f} s", flush=True)
    path = args.out / "garments.png"
    img = compose(rows)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {path} ({img.shape[1]}x{img.shape[0]}, {path.stat().st_size / 1024:.0f} KB) "
          f"in {time.time() - start:.1f} s")


if __name__ == "__main__":
    main()
