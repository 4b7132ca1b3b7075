"""Training rate over consecutive windows of 20 updates in one process, right after compiling and later, and ways
of dispatching them: keys made ahead, waiting on each update, K updates per call (one lax.scan). Why: the first
updates after compiling run slower on a GPU (docs/benchmarks.md, session 26). bfloat16 compute.

    python tools/gpu/train_windows.py tssm      # one JSON line
"""

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks.worldmodel import CONFIGS, _block, episodes  # noqa: E402
from worldmodel import data as wdata  # noqa: E402
from worldmodel import parallel  # noqa: E402
from worldmodel.config import load_config  # noqa: E402
from worldmodel.train import init_state, make_step, step_key  # noqa: E402

N = 20  # updates per window


def main(name: str) -> dict:
    cfg = load_config(CONFIGS / f"{name}.yaml", ["model.compute_dtype=bfloat16"])
    mesh = parallel.make_mesh(None)
    graphdef, tx, state = init_state(cfg)
    state = parallel.replicate(state, mesh)
    _, sampled = make_step(graphdef, tx, cfg, mesh)
    dev = parallel.replicate_host(wdata.to_steps(episodes(n=64, T=21, size=64, seed=0), cfg.model.image), mesh)
    state, m = sampled(state, dev, step_key(0, 0))  # compiles
    _block(m)
    out = {"bench": "train_windows", "model": name, "device": jax.devices()[0].device_kind}

    def window(label, keys, sync=False):
        nonlocal state, m
        t0 = time.perf_counter()
        for k in keys:
            state, m = sampled(state, dev, k)
            if sync:
                _block(m)
        _block((state.params, m))
        out[f"{label}_ups"] = len(keys) / (time.perf_counter() - t0)

    for rep in range(2):  # updates 1-20 right after compiling, then 21-40
        window(f"plain_{rep}", [step_key(0, rep * N + i) for i in range(1, N + 1)])
    keys = [step_key(0, i) for i in range(N)]
    _block(keys)
    window("prekeys", keys)
    window("synced", keys, sync=True)
    for K in (4, 10):
        def multi(s, i0):
            def body(s, i):
                s, m = sampled(s, dev, step_key(0, i))
                return s, m["loss"]
            return jax.lax.scan(body, s, i0 + jnp.arange(K))

        run = jax.jit(multi, donate_argnums=0)
        state, loss = run(state, 0)  # compiles
        _block(loss)
        t0 = time.perf_counter()
        for c in range(N // K):
            state, loss = run(state, c * K)
        _block((state.params, loss))
        out[f"scan{K}_ups"] = N / (time.perf_counter() - t0)
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1])))
