"""Synthetic episodes in the dataset's layout, for tests and benchmarks (no simulator needed).

A coloured square sits on a dark table; each action's place point (a[2:4]) is where the square goes next, and
the reward is higher the closer it lands to the image centre. The dynamics are learnable from (image, action)
alone, which is what the overfitting tests need.
"""

from __future__ import annotations

import numpy as np


def episodes(n: int = 4, T: int = 21, size: int = 64, seed: int = 0) -> dict[str, np.ndarray]:
    """Dict of arrays with the datagen field names: rgb, depth, mask (E, T, ...), action (E, T-1, 4), reward."""
    rng = np.random.default_rng(seed)
    action = rng.uniform(-0.8, 0.8, (n, T - 1, 4)).astype(np.float32)
    rgb = np.full((n, T, size, size, 3), 20, np.uint8)
    mask = np.zeros((n, T, size, size), np.uint8)
    reward = np.zeros((n, T - 1), np.float32)
    half = max(size // 10, 1)
    colour = rng.integers(80, 256, (n, 3), dtype=np.uint8)
    for e in range(n):
        pos = rng.uniform(-0.5, 0.5, 2)
        for t in range(T):
            if t > 0:
                pos = action[e, t - 1, 2:]
                reward[e, t - 1] = 0.5 - 0.5 * float(np.abs(pos).mean())
            col, row = np.floor((pos + 1) * size / 2).astype(int)
            r0, r1 = max(row - half, 0), min(row + half, size)
            c0, c1 = max(col - half, 0), min(col + half, size)
            rgb[e, t, r0:r1, c0:c1] = colour[e]
            mask[e, t, r0:r1, c0:c1] = 1
    depth = np.where(mask > 0, 1.47, 1.5).astype(np.float32)
    return {"rgb": rgb, "depth": depth, "mask": mask, "action": action, "reward": reward}
