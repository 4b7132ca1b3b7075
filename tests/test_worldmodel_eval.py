"""World-model evaluation: SSIM against a direct evaluation, tables, figures."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from worldmodel.config import load_config
from worldmodel.evaluate import evaluate_runs
from worldmodel.ssim import gaussian_window, ssim
from worldmodel.synthetic import episodes as synthetic
from worldmodel.train import train

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "worldmodel"


def _ssim_direct(a, b, size=11, sigma=1.5):
    g = gaussian_window(size, sigma)
    w = np.outer(g, g)
    c1, c2 = 0.01**2, 0.03**2
    vals = []
    for c in range(a.shape[-1]):
        for i in range(a.shape[0] - size + 1):
            for j in range(a.shape[1] - size + 1):
                pa, pb = a[i:i + size, j:j + size, c], b[i:i + size, j:j + size, c]
                ma, mb = (w * pa).sum(), (w * pb).sum()
                va, vb = (w * (pa - ma) ** 2).sum(), (w * (pb - mb) ** 2).sum()
                cov = (w * (pa - ma) * (pb - mb)).sum()
                vals.append((2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))
    return float(np.mean(vals))


def test_ssim_matches_direct_definition():
    rng = np.random.default_rng(0)
    a = rng.random((16, 16, 2)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1).astype(np.float32)
    assert abs(float(ssim(jnp.asarray(a), jnp.asarray(b))) - _ssim_direct(a, b)) < 1e-4
    assert abs(float(ssim(jnp.asarray(a), jnp.asarray(a))) - 1.0) < 1e-5
    noisier = np.clip(a + rng.normal(0, 0.3, a.shape), 0, 1).astype(np.float32)
    assert float(ssim(jnp.asarray(a), jnp.asarray(noisier))) < float(ssim(jnp.asarray(a), jnp.asarray(b)))


def test_eval_writes_tables_and_figures(tmp_path):
    eps = synthetic(n=2, T=6, size=64, seed=4)
    cfg = load_config(CONFIGS / "rssm-tiny.yaml", ["train.ckpt_every=2", "data.seq_len=4", "train.log_every=1"])
    train(cfg, eps, tmp_path / "rssm", steps=2, progress=False)
    rows = evaluate_runs([str(tmp_path / "rssm")], None, tmp_path / "eval", loader=lambda c: eps)
    row = rows["rssm"]
    for k in ("post", "prior1", "prior2", "prior3"):
        assert np.isfinite(row[k]["mse"]) and 0 < row[k]["ssim"] <= 100 and np.isfinite(row[k]["reward_mse"])
    # prior-k is scored for every cut with a target: T - k per episode
    assert [row[f"prior{k}"]["count"] for k in (1, 2, 3)] == [2 * 5, 2 * 4, 2 * 3]
    assert row["post"]["count"] == 2 * 6
    saved = json.loads((tmp_path / "eval" / "tables.json").read_text())
    assert saved["rssm"]["step"] == 2
    md = (tmp_path / "eval" / "tables.md").read_text()
    assert "Table 5.3" in md and "Table 5.4" in md and "| rssm |" in md
    for png in ("rollout.png", "curves.png"):
        assert (tmp_path / "eval" / png).read_bytes()[:4] == b"\x89PNG"
