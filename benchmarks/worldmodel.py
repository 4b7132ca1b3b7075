"""World-model speed and memory: training updates/s at Table 5.1's size and imagination steps/s.

Prints one JSON object per measurement. Compilation is timed separately from steady state. Data are synthetic
episodes kept on the device and sampled inside the step, as `worldmodel train` does when the dataset fits.

    python benchmarks/worldmodel.py --models rssm tssm --steps 20
    python benchmarks/worldmodel.py --models tssm --imagine-only --candidates 5000 --horizon 3
    python benchmarks/worldmodel.py --models rssm tssm --decoder-only --repeats 3   # the decoder's share
    python benchmarks/worldmodel.py --models tssm --train-only --devices 1 2 4 --weak   # batch 50 per GPU
    python benchmarks/worldmodel.py --models rssm tssm --flops   # an update's matmul work, the matmul rate here

``--devices N ...`` trains on the first N devices for each N (data parallel, as ``worldmodel train``): strong
scaling splits ``--batch`` over them, ``--weak`` gives each device ``--batch`` sequences.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402
from jax.extend import core as jcore  # noqa: E402

from clothwm.hugepages import reexec_with_huge_pages  # noqa: E402
from worldmodel import data as wdata  # noqa: E402
from worldmodel import parallel  # noqa: E402
from worldmodel.config import load_config  # noqa: E402
from worldmodel.models import build_model  # noqa: E402
from worldmodel.synthetic import episodes  # noqa: E402
from worldmodel.train import init_state, make_step, step_key  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "worldmodel"


def _device(n=None):
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '?')} x{n or jax.device_count()}"


def _peak_bytes():
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _block(tree):
    jax.tree.map(lambda x: x.block_until_ready() if hasattr(x, "block_until_ready") else x, tree)


def bench_train(name: str, steps: int, batch: int, seq: int, n_episodes: int, overrides, profile=None,
                devices=None, warmup: int | None = None):
    cfg = load_config(CONFIGS / f"{name}.yaml", [f"data.batch={batch}", f"data.seq_len={seq}", *overrides])
    mesh = parallel.make_mesh(jax.devices()[:devices] if devices else None)
    graphdef, tx, state = init_state(cfg)
    state = parallel.replicate(state, mesh)
    _, sampled = make_step(graphdef, tx, cfg, mesh)
    dev = parallel.replicate_host(wdata.to_steps(episodes(n=n_episodes, T=21, size=64, seed=0),
                                                 cfg.model.image), mesh)
    t0 = time.perf_counter()
    state, m = sampled(state, dev, step_key(0, 0))
    _block(m)
    compile_s = time.perf_counter() - t0
    # Untimed updates first: on a GPU the first ones after compiling run slower (TSSM on one H100: 45 updates/s
    # over updates 2-21, 54 over 22-41; docs/benchmarks.md), and a training run lives in the steady state.
    warmup = (0 if jax.default_backend() == "cpu" else 20) if warmup is None else warmup
    for i in range(1, warmup + 1):
        state, m = sampled(state, dev, step_key(0, i))
    _block(m)
    t0 = time.perf_counter()
    losses = []  # device scalars, read after the timing (a read per update would stall the device)
    for i in range(warmup + 1, warmup + steps + 1):
        state, m = sampled(state, dev, step_key(0, i))
        losses.append(m["loss"])
    _block((state.params, m))
    dt = time.perf_counter() - t0
    if profile:  # two more updates under XLA's profiler (a Perfetto trace: per-op device time)
        with jax.profiler.trace(f"{profile}/train-{name}", create_perfetto_trace=True):
            for i in range(warmup + steps + 1, warmup + steps + 3):
                state, m = sampled(state, dev, step_key(0, i))
            _block((state.params, m))
    return {"bench": "train", "model": name, "device": _device(mesh.size), "devices": mesh.size, "batch": batch,
            "seq_len": seq, "updates_per_s": steps / dt, "samples_per_s": steps * batch * seq / dt,
            "s_per_update": dt / steps, "compile_s": compile_s, "warmup_updates": warmup,
            "peak_device_bytes": _peak_bytes(), "loss": float(m["loss"]), "finite": bool(m["finite"]),
            "losses": [float(x) for x in jax.device_get(losses)]}


def _matmul_flops(jaxpr, times: int = 1) -> int:
    """Multiply-add work (2 FLOPs each) of every dot_general in ``jaxpr``, loop bodies times their trip counts."""
    total = 0
    for e in jaxpr.eqns:
        if e.primitive.name == "dot_general":
            (contract, _), _ = e.params["dimension_numbers"]
            k = int(np.prod([e.invars[0].aval.shape[i] for i in contract]))
            total += times * 2 * int(np.prod(e.outvars[0].aval.shape)) * k
        trips = e.params.get("length", 1) if e.primitive.name == "scan" else 1
        for v in e.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                sub = sub.jaxpr if isinstance(sub, jcore.ClosedJaxpr) else sub
                if isinstance(sub, jcore.Jaxpr):
                    total += _matmul_flops(sub, times * trips)
    return total


def bench_flops(name: str, batch: int, seq: int, overrides) -> dict:
    """The matmul work of one training update (as traced for this backend: the CPU's convolutions are matmuls)."""
    cfg = load_config(CONFIGS / f"{name}.yaml", [f"data.batch={batch}", f"data.seq_len={seq}", *overrides])
    graphdef, tx, state = init_state(cfg)
    _, sampled = make_step(graphdef, tx, cfg)
    dev = wdata.to_steps(episodes(n=4, T=21, size=64, seed=0), cfg.model.image)
    jaxpr = jax.make_jaxpr(sampled)(state, dev, step_key(0, 0)).jaxpr
    return {"bench": "train_flops", "model": name, "batch": batch, "seq_len": seq, "device": _device(),
            "matmul_gflop_per_update": _matmul_flops(jaxpr) / 1e9}


def bench_matmul_rate(shapes=((4096, 4096, 4096), (62500, 512, 64), (2500, 1024, 3200), (5000, 600, 600)),
                      repeats: int = 5) -> dict:
    """float32 GFLOP/s of single jitted matmuls (median of ``repeats``): what bounds an update's matmul work."""
    rates, f = {}, jax.jit(jnp.matmul)
    for m, k, n in shapes:
        a, b = jnp.ones((m, k)), jnp.ones((k, n))
        f(a, b).block_until_ready()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            f(a, b).block_until_ready()
            times.append(time.perf_counter() - t0)
        rates[f"{m}x{k}x{n}"] = round(2 * m * k * n / float(np.median(times)) / 1e9, 1)
    return {"bench": "matmul_rate", "device": _device(), "float32_gflop_per_s": rates}


def curve_gap(losses, reference, window: int = 20) -> float:
    """Largest relative gap between two loss curves' moving averages over ``window`` updates."""
    kernel = np.ones(window) / window
    a, b = (np.convolve(np.asarray(x, float), kernel, "valid") for x in (losses, reference))
    return float(np.max(np.abs(a - b) / np.abs(b)))


def bench_imagine(name: str, candidates: int, horizon: int, observed: int, repeats: int, uncached: bool):
    cfg = load_config(CONFIGS / f"{name}.yaml").model
    model = build_model(cfg, 0)
    eps = episodes(n=1, T=observed, size=64, seed=1)
    b = jax.tree.map(lambda x: x.reshape((1, observed) + x.shape[1:]),
                     wdata.to_batch(wdata.to_steps(eps, cfg.image), cfg.image))
    _, ctx = jax.jit(lambda i, a, f: model.observe(i, a, f))(b["images"], b["actions"], b["is_first"])
    acts = jax.random.uniform(jax.random.key(0), (candidates, horizon, 4), minval=-1, maxval=1)
    out = []
    graphdef, params = nnx.split(model)

    @jax.jit
    def cached(p, c, a):  # parameters as arguments, as the planner passes them (not folded in as constants)
        m = nnx.merge(graphdef, p)
        return m.reward(m.imagine(c, a, None)).sum(1)

    variants = [("cached", lambda c, a: cached(params, c, a))]
    if uncached and name.startswith("tssm"):
        imgs = jnp.broadcast_to(b["images"], (candidates,) + b["images"].shape[1:])
        acts_obs = jnp.broadcast_to(b["actions"], (candidates,) + b["actions"].shape[1:])
        first = jnp.broadcast_to(b["is_first"], (candidates, observed))
        f = jax.jit(lambda a: model.reward(model.imagine_uncached(imgs, acts_obs, first, a, None)).sum(1))
        variants.append(("uncached", lambda c, a: f(a)))
    for label, fn in variants:
        t0 = time.perf_counter()
        _block(fn(ctx, acts))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(repeats):
            r = fn(ctx, acts)
        _block(r)
        dt = (time.perf_counter() - t0) / repeats
        out.append({"bench": "imagine", "model": name, "variant": label, "device": _device(),
                    "candidates": candidates, "horizon": horizon, "observed": observed,
                    "s_per_call": dt, "candidate_steps_per_s": candidates * horizon / dt,
                    "compile_s": compile_s})
    return out


def bench_decoder(name: str, batch: int, seq: int, repeats: int):
    """The image decoder alone, forward + backward of a squared loss over batch x seq frames (its share of an
    update; on the CPU it runs in pieces, as in training)."""
    cfg = load_config(CONFIGS / f"{name}.yaml").model
    graphdef, params = nnx.split(build_model(cfg, 0).decoder)
    feats = jax.random.normal(jax.random.key(0), (batch, seq, cfg.feature_dim))
    w = jax.random.normal(jax.random.key(1), (batch, seq, cfg.image.size, cfg.image.size, cfg.image.out_channels))
    grad = jax.jit(jax.grad(lambda p, x: jnp.sum(w * nnx.merge(graphdef, p)(x) ** 2), argnums=(0, 1)))
    t0 = time.perf_counter()
    _block(grad(params, feats))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(grad(params, feats))
        times.append(time.perf_counter() - t0)
    return {"bench": "decoder", "model": name, "device": _device(), "frames": batch * seq,
            "s_median": float(np.median(times)), "s_all": times, "compile_s": compile_s}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--models", nargs="+", default=["rssm", "tssm"])
    p.add_argument("--steps", type=int, default=20, help="timed training updates")
    p.add_argument("--warmup", type=int, default=None,
                   help="untimed training updates after compiling, before the timed ones (default: 20 on an "
                        "accelerator, 0 on the CPU)")
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--seq", type=int, default=50)
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--set", action="append", default=[], help="config override for the training bench")
    p.add_argument("--imagine-only", action="store_true")
    p.add_argument("--train-only", action="store_true")
    p.add_argument("--decoder-only", action="store_true",
                   help="only the image decoder's forward + backward over --batch x --seq frames (--repeats)")
    p.add_argument("--candidates", type=int, default=5000)
    p.add_argument("--horizon", type=int, default=3)
    p.add_argument("--observed", type=int, default=10)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--no-uncached", action="store_true")
    p.add_argument("--flops", action="store_true",
                   help="only count an update's matmul FLOPs per model, then time float32 matmuls here")
    p.add_argument("--profile", metavar="DIR", help="also trace two training updates into DIR (jax.profiler)")
    p.add_argument("--devices", type=int, nargs="+", default=None, metavar="N",
                   help="train on the first N devices, once per N (default: all of them)")
    p.add_argument("--weak", action="store_true", help="--batch sequences per device (default: in all)")
    p.add_argument("--losses", action="store_true",
                   help="record every update's loss, and with several --devices the curves' largest relative gap "
                        "to the first count's (20-update moving averages; strong scaling: the same batches)")
    args = p.parse_args(argv)
    if args.flops:
        for name in args.models:
            print(json.dumps(bench_flops(name, args.batch, args.seq, args.set)), flush=True)
        print(json.dumps(bench_matmul_rate()), flush=True)
        return 0
    for name in args.models:
        if args.decoder_only:
            print(json.dumps(bench_decoder(name, args.batch, args.seq, args.repeats)), flush=True)
            continue
        if not args.imagine_only:
            first = None
            for n in args.devices or [None]:
                batch = args.batch * (n or jax.device_count()) if args.weak else args.batch
                rec = bench_train(name, args.steps, batch, args.seq, args.episodes, args.set, args.profile, n,
                                  args.warmup)
                losses = rec.pop("losses")
                if args.losses:
                    first = first or losses
                    rec |= {"losses": losses, "loss_curve_gap": curve_gap(losses, first)}
                print(json.dumps(rec | {"weak_scaling": args.weak}), flush=True)
        if not args.train_only:
            for rec in bench_imagine(name, args.candidates, args.horizon, args.observed, args.repeats,
                                     not args.no_uncached):
                print(json.dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    reexec_with_huge_pages()  # as the command lines do (clothwm/hugepages.py)
    np.set_printoptions(precision=4)
    sys.exit(main())
