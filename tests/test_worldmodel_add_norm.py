"""The fused residual add + LayerNorm (Pallas, interpret mode here) equals XLA's add then flax's LayerNorm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from worldmodel import add_norm as an


def _ln(d, dtype):
    ln = nnx.LayerNorm(d, dtype=dtype, rngs=nnx.Rngs(0))
    ln.scale.set_value(jax.random.uniform(jax.random.key(1), (d,), minval=0.5, maxval=1.5))
    ln.bias.set_value(jax.random.normal(jax.random.key(2), (d,)))
    return ln


@pytest.mark.parametrize("dtype,with_y", [(jnp.float32, True), (jnp.bfloat16, True), (jnp.float32, False)])
def test_kernel_equals_xla(dtype, with_y):
    # 37 rows (the last program of 8 is partial), 24 features (a block of 32), an offset mean and a large scale
    d = 24
    k1, k2 = jax.random.split(jax.random.key(0))
    x = (3.0 + 2.0 * jax.random.normal(k1, (37, d))).astype(dtype)
    y = jax.random.normal(k2, (37, d)).astype(dtype) if with_y else None
    ln = _ln(d, dtype)
    got = an.fused(x, y, ln.scale[...], ln.bias[...], ln.epsilon, dtype, interpret=True)
    want_s = x + y if with_y else x
    if with_y:
        s, out = got
        assert s.dtype == dtype
        np.testing.assert_array_equal(np.asarray(s, np.float32), np.asarray(want_s, np.float32))
    else:
        out = got
    assert out.dtype == dtype
    tol = 1e-5 if dtype == jnp.float32 else 2e-2
    np.testing.assert_allclose(np.asarray(out, np.float32), np.asarray(ln(want_s), np.float32), atol=tol, rtol=tol)
    # and it normalises: with unit scale and no bias each row has mean 0 and variance 1
    unit = an.fused(x + y if with_y else x, None, jnp.ones(d), jnp.zeros(d), ln.epsilon, jnp.float32,
                    interpret=True)
    np.testing.assert_allclose(unit.mean(1), 0.0, atol=1e-5)
    np.testing.assert_allclose(unit.var(1), 1.0, atol=1e-3)


def test_add_norm_takes_any_leading_shape(monkeypatch):
    ln = _ln(16, jnp.float32)
    x, y = jax.random.normal(jax.random.key(3), (2, 2, 5, 16))
    want = ln(x + y)
    monkeypatch.setattr(an, "INTERPRET", True)
    s, got = jax.vmap(lambda x, y: an.add_norm(ln, x, y))(x, y)  # under vmap, as the planner runs it
    assert got.shape == (2, 5, 16)
    np.testing.assert_allclose(s, x + y, atol=1e-6)
    np.testing.assert_allclose(got, want, atol=1e-5)
