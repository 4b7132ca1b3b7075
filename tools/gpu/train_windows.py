"""Training rate over consecutive windows of 20 updates in one process, right after compiling and later, and ways
of dispatching them: keys made ahead, waiting on each update, K updates per call (one lax.scan). Why: the first
updates after compiling run slower on a GPU (docs/benchmarks.md, session 26). bfloat16 compute.

    python tools/gpu/train_windows.py tssm      # one JSON line
"""
import json, sys, time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import jax, jax.numpy as jnp
from benchmarks.worldmodel import CONFIGS, episodes
from worldmodel import data as wdata, parallel
from worldmodel.config import load_config
from worldmodel.train import init_state, make_step, step_key
name = sys.argv[1]; N = 20
cfg = load_config(CONFIGS / f"{name}.yaml", ["model.compute_dtype=bfloat16"])
mesh = parallel.make_mesh(None)
graphdef, tx, state = init_state(cfg)
state = parallel.replicate(state, mesh)
_, sampled = make_step(graphdef, tx, cfg, mesh)
dev = parallel.replicate_host(wdata.to_steps(episodes(n=64, T=21, size=64, seed=0), cfg.model.image), mesh)
def block(x): jax.tree.map(lambda a: a.block_until_ready(), x)
state, m = sampled(state, dev, step_key(0, 0)); block(m)
out = {"model": name, "device": str(jax.devices()[0].device_kind)}
for rep in range(2):
    t0 = time.perf_counter(); disp = []
    for i in range(1, N + 1):
        k = step_key(0, i); t1 = time.perf_counter()
        state, m = sampled(state, dev, k); disp.append(time.perf_counter() - t1)
    block((state.params, m)); out[f"plain_ups_{rep}"] = N / (time.perf_counter() - t0)
    out[f"dispatch_ms_median_{rep}"] = 1e3 * sorted(disp)[N // 2]
keys = [step_key(0, i) for i in range(N)]; block(keys)
t0 = time.perf_counter()
for k in keys: state, m = sampled(state, dev, k)
block((state.params, m)); out["prekeys_ups"] = N / (time.perf_counter() - t0)
t0 = time.perf_counter()
for k in keys: state, m = sampled(state, dev, k); block(m)
out["synced_ups"] = N / (time.perf_counter() - t0)
for K in (4, 10):
    def multi(s, i0):
        def body(s, i):
            s, m = sampled(s, dev, step_key(0, i))
            return s, m["loss"]
        return jax.lax.scan(body, s, i0 + jnp.arange(K))
    mj = jax.jit(multi, donate_argnums=0)
    t0 = time.perf_counter(); state, l = mj(state, 0); block(l); out[f"scan{K}_compile_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for c in range(N // K): state, l = mj(state, c * K)
    block((state.params, l)); out[f"scan{K}_ups"] = N / (time.perf_counter() - t0)
print(json.dumps(out))
