"""The candidates' shared-context attention: the fused kernel (Pallas, interpret mode here) equals the XLA form."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from worldmodel import add_norm
from worldmodel import context_attention as ca
from worldmodel.config import load_config
from worldmodel.models import build_model

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "worldmodel"


def _arrays(n, t, dtype, earlier=1, heads=2, dim=16):
    """This step's (n, 3, heads, dim) queries/keys/values, ``earlier`` steps' keys and values, a context."""
    ks = iter(jax.random.split(jax.random.key(0), 3 + 2 * earlier))
    draw = lambda *shape: jax.random.normal(next(ks), shape).astype(dtype)  # noqa: E731
    keys = [draw(n, heads, dim) for _ in range(earlier)]
    values = [draw(n, heads, dim) for _ in range(earlier)]
    return draw(n, 3, heads, dim), keys, values, draw(t, heads, dim), draw(t, heads, dim)


def _xla(qkv, keys, values, ck, cv, valid, scale):
    """The XLA form for the kernel's arguments: all steps visible, this one last."""
    kn, vn = jnp.stack(keys + [qkv[:, 1]], 1), jnp.stack(values + [qkv[:, 2]], 1)
    return ca.xla(qkv[:, 0], kn, vn, jnp.ones(kn.shape[1], bool), ck, cv, valid, scale)


@pytest.mark.parametrize("dtype,earlier", [(jnp.float32, 0), (jnp.float32, 2), (jnp.bfloat16, 0)])
def test_kernel_equals_xla(dtype, earlier):
    # 150 candidates: the last tile of 64 is partial; 21 context steps (a block of 32), 0-8 hidden
    qkv, keys, values, ck, cv = _arrays(150, 21, dtype, earlier)
    valid = jnp.arange(21) >= 9
    want = _xla(qkv, keys, values, ck, cv, valid, 0.25)
    got = ca.fused(qkv, keys, values, ck, cv, valid, 0.25, interpret=True)
    assert got.dtype == want.dtype == dtype
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32), atol=1e-5)
    # and it is attention: with the context hidden and no earlier step, each candidate gets its own value
    alone = ca.fused(qkv, [], [], ck, cv, jnp.zeros(21, bool), 0.25, interpret=True)
    np.testing.assert_allclose(np.asarray(alone, np.float32), np.asarray(qkv[:, 2], np.float32), atol=1e-6)


def test_kernel_under_vmap_equals_xla():
    """The planner vmaps over envs, each with its own context."""
    q, keys, values, ck, cv = _arrays(70, 5, jnp.float32)
    qs, cks, cvs = jnp.stack([q, -q, 2 * q]), jnp.stack([ck, ck, -ck]), jnp.stack([cv, 3 * cv, cv])
    valid = jnp.array([[1, 1, 1, 1, 1], [0, 0, 1, 1, 1], [0, 0, 0, 0, 0]], bool)

    def run(f):
        return jax.vmap(lambda q, ck, cv, m: f(q, ck, cv, m))(qs, cks, cvs, valid)

    got = run(lambda q, ck, cv, m: ca.fused(q, keys, values, ck, cv, m, 0.5, interpret=True))
    want = run(lambda q, ck, cv, m: _xla(q, keys, values, ck, cv, m, 0.5))
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_tssm_candidates_through_the_kernels_match_one_by_one(monkeypatch):
    """The TSSM's planning path with the kernels (forced here, as on a GPU) and fused weights (the planner's copy)
    equals imagining each candidate alone in XLA (no shared context: attention over the broadcast history)."""
    model = build_model(load_config(CONFIGS / "tssm-tiny.yaml").model, seed=1)
    k1, k2 = jax.random.split(jax.random.key(0))
    images = jax.random.uniform(k1, (1, 6, 64, 64, 3)) - 0.5
    actions = jax.random.uniform(k2, (1, 6, 4), minval=-1, maxval=1)
    _, ctx = model.observe(images, actions, jnp.zeros((1, 6), bool).at[:, 2].set(True))
    cands = jax.random.uniform(jax.random.key(3), (5, 2, 4), minval=-1, maxval=1)
    alone = [model.imagine(ctx, cands[j:j + 1]) for j in range(5)]
    monkeypatch.setattr(ca, "INTERPRET", True)
    monkeypatch.setattr(add_norm, "INTERPRET", True)
    fused = nnx.clone(model)
    fused.fuse_weights()
    many = fused.imagine(ctx, cands)
    for j, one in enumerate(alone):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x[j:j + 1], y, atol=1e-5), many, one)
