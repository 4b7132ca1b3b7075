"""Same-process A/B of a full-size training update: variants of ``worldmodel.layers`` module constants.

    python tools/train_ab.py --model rssm --rounds 14 A: B:CPU_FRAMES_PER_PIECE=20

Each variant (``NAME:`` then ``CONSTANT=VALUE,...``; empty: as the code is) is traced with its constants set
(they are read while tracing), compiled, and the variants' updates are then interleaved, the order reversed
every round. Why: on a shared CPU whose speed swings by ±15 % for minutes at a time, separate processes compare
badly; interleaved updates see the same swings. Prints each variant's median and fastest update and the median
of the paired ratios against the first, as JSON lines.
"""

from __future__ import annotations

import argparse
import ast
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clothwm.hugepages import reexec_with_huge_pages  # noqa: E402


def parse_variant(text: str) -> tuple[str, dict]:
    """``"B:CPU_FRAMES_PER_PIECE=20,PER_TAP_CHANNELS=32"`` -> ("B", {...}); values are Python literals."""
    name, _, body = text.partition(":")
    consts = {}
    for item in filter(None, body.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise SystemExit(f"variant {name!r}: {item!r} is not CONSTANT=VALUE")
        consts[key.strip()] = ast.literal_eval(value.strip())
    return name, consts


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("variants", nargs="+", help="NAME:CONSTANT=VALUE,... (at least two)")
    p.add_argument("--model", default="rssm", help="configs/worldmodel/<model>.yaml")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--seq", type=int, default=50)
    args = p.parse_args(argv)
    reexec_with_huge_pages(argv)  # as the command lines run (clothwm/hugepages.py)

    import jax

    from worldmodel import data as wdata
    from worldmodel import layers, parallel
    from worldmodel.config import load_config
    from worldmodel.synthetic import episodes
    from worldmodel.train import init_state, make_step, step_key

    variants = dict(parse_variant(v) for v in args.variants)
    if len(variants) < 2:
        raise SystemExit("give at least two variants with different names")
    for name, consts in variants.items():
        for key in consts:
            if not hasattr(layers, key):
                raise SystemExit(f"variant {name!r}: worldmodel.layers has no constant {key!r}")
    cfg = load_config(ROOT / "configs" / "worldmodel" / f"{args.model}.yaml",
                      [f"data.batch={args.batch}", f"data.seq_len={args.seq}"])
    mesh = parallel.make_mesh(None)
    graphdef, tx, state = init_state(cfg)
    dev = parallel.replicate_host(wdata.to_steps(episodes(n=64, T=21, size=64, seed=0), cfg.model.image), mesh)
    defaults = {key: getattr(layers, key) for consts in variants.values() for key in consts}
    runs = {}
    for name, consts in variants.items():
        for key, value in {**defaults, **consts}.items():
            setattr(layers, key, value)
        _, sampled = make_step(graphdef, tx, cfg, mesh)
        own = jax.tree.map(lambda x: x.copy(), state)  # the step donates its state
        for i in range(2):  # trace and compile with this variant's constants; the second call's state (the
            own, m = sampled(own, dev, step_key(0, i))  # step's own output) may trace once more
            jax.block_until_ready(m)
        runs[name] = {"step": sampled, "state": own, "times": [], "loss": float(m["loss"]),
                      "traces": sampled._cache_size()}
    for key, value in defaults.items():
        setattr(layers, key, value)
    names = list(variants)
    for r in range(args.rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            run = runs[name]
            t0 = time.perf_counter()
            run["state"], m = run["step"](run["state"], dev, step_key(0, r + 2))
            jax.block_until_ready(m)
            run["times"].append(time.perf_counter() - t0)
    for name in names:  # a program traced again in the timed rounds would hold another variant's constants
        if runs[name]["step"]._cache_size() != runs[name]["traces"]:
            raise SystemExit(f"variant {name!r} was traced again while timed: its timings are not its own")
    first = runs[names[0]]["times"]
    for name in names:
        ts = runs[name]["times"]
        print(json.dumps({"bench": "train_ab", "model": args.model, "variant": name, "constants": variants[name],
                          "s_median": statistics.median(ts), "s_min": min(ts), "s_all": ts,
                          "first_loss": runs[name]["loss"],
                          "ratio_to_first_median": statistics.median(t / f for t, f in zip(ts, first)),
                          "device": jax.devices()[0].device_kind}))


if __name__ == "__main__":
    main()
