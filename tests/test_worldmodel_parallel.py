"""Data parallelism: the 8-device (CPU) update, and a 3-device one with an uneven split of the batch, equal the
1-device update within float tolerance; a streamed batch that does not split evenly is a clear error."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    assert jax.device_count() == 8, jax.devices()
    from worldmodel import data as wdata, parallel
    from worldmodel.config import load_config
    from worldmodel.synthetic import episodes
    from worldmodel.train import init_state, make_step, step_key

    cfg = load_config("configs/worldmodel/tssm-tiny.yaml", ["data.batch=8", "model.tssm.dropout=0.0"])
    steps = wdata.to_steps(episodes(n=4, T=5, size=64, seed=1), cfg.model.image)
    out = {}
    for n in (1, 8, 3):  # 8 rows over 3 devices: XLA pads the uneven split
        mesh = parallel.make_mesh(jax.devices()[:n])
        graphdef, tx, state = init_state(cfg)
        state = parallel.replicate(state, mesh)
        _, sampled = make_step(graphdef, tx, cfg, mesh)
        dev = parallel.replicate_host(steps, mesh)
        for i in range(2):
            state, m = sampled(state, dev, step_key(0, i))
        out[n] = (jax.device_get(state.params), float(m["loss"]))
        if n == 8:
            leaf = jax.tree.leaves(state.params)[0]
            assert len(leaf.sharding.device_set) == 8
    p1, l1 = out[1]
    for n in (8, 3):
        pn, ln = out[n]
        assert abs(l1 - ln) <= 1e-4 * abs(l1), (n, l1, ln)
        err = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in
                  zip(jax.tree.leaves(p1), jax.tree.leaves(pn)))
        assert err < 1e-4, (n, err)
    # Streamed from the host, each window is split on the host: an uneven split is a clear error, not a crash.
    import tempfile
    from clothwm.config import ConfigError
    from worldmodel.train import train
    stream = load_config("configs/worldmodel/tssm-tiny.yaml", ["data.batch=6", "data.in_memory=never"])
    try:
        train(stream, episodes(n=4, T=5, size=64, seed=1), tempfile.mkdtemp(), steps=1, progress=False)
        raise AssertionError("an uneven streamed split trained")
    except ConfigError as e:
        assert "6 is not divisible by the 8 devices" in str(e), e
    print("OK", l1, out[8][1], out[3][1])
""")


def test_eight_device_step_matches_one_device():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "OK" in res.stdout
