"""Structural similarity (Wang et al. 2004) in JAX: 11x11 Gaussian window (sigma 1.5), K1 = 0.01, K2 = 0.03.

Images (..., H, W, C) with values in [0, data_range]; local statistics over VALID windows; the SSIM map is
averaged over positions and channels. Tested against a direct NumPy evaluation of the same definition.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    x = np.arange(size) - (size - 1) / 2
    g = np.exp(-(x**2) / (2 * sigma**2))
    return (g / g.sum()).astype(np.float32)


def _filter(x, g):
    """Separable VALID filtering of (N, H, W, C) along H then W."""
    k = len(g)
    H, W = x.shape[1], x.shape[2]
    x = sum(g[i] * x[:, i:H - k + 1 + i] for i in range(k))
    return sum(g[i] * x[:, :, i:W - k + 1 + i] for i in range(k))


def ssim(a, b, data_range: float = 1.0, size: int = 11, sigma: float = 1.5):
    """Mean SSIM of each image pair: (..., H, W, C) x 2 -> (...)."""
    lead = a.shape[:-3]
    a = jnp.reshape(a, (-1,) + a.shape[-3:]).astype(jnp.float32)
    b = jnp.reshape(b, (-1,) + b.shape[-3:]).astype(jnp.float32)
    size = min(size, a.shape[1], a.shape[2])
    g = gaussian_window(size, sigma)
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mu_a, mu_b = _filter(a, g), _filter(b, g)
    var_a = _filter(a * a, g) - mu_a**2
    var_b = _filter(b * b, g) - mu_b**2
    cov = _filter(a * b, g) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return jnp.mean(s, axis=(1, 2, 3)).reshape(lead)
