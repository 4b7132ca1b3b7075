"""The whole pipeline in one command: data -> both world models -> offline tables -> live closed-loop eval.

    clothwm quickstart                                     # configs/quickstart/cpu.yaml: minutes on a laptop CPU
    clothwm quickstart --config configs/quickstart/gpu.yaml --out runs/full

Every stage resumes: datagen skips finished segments, training continues from the last checkpoint (and is done
when it has the configured updates), the live evaluation reuses finished agent records. This module sits above the
four packages (it only calls their public entry points); nothing imports it.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from clothwm.config import check, load

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class ModelRun:
    config: str  # a worldmodel config file
    steps: int  # updates
    set: tuple[str, ...] = ()  # KEY=VALUE overrides

    def __post_init__(self):
        check(self.steps >= 1, "steps", "must be >= 1")


@dataclasses.dataclass(frozen=True)
class QuickstartConfig:
    datagen: str = "configs/datagen/tiny.yaml"  # datagen config of the training (and held-out) dataset
    datagen_set: tuple[str, ...] = ()  # overrides of the training dataset's config
    heldout_set: tuple[str, ...] = ("seed=1000", "episodes=2")  # a held-out dataset for the offline tables
    # name -> a world model to train; each also becomes an MPC agent of the live evaluation
    models: dict[str, ModelRun] = dataclasses.field(default_factory=lambda: {
        "rssm": ModelRun("configs/worldmodel/rssm-tiny.yaml", 200),
        "tssm": ModelRun("configs/worldmodel/tssm-tiny.yaml", 200),
    })
    eval: str = "configs/eval/tiny.yaml"  # planners eval config of the live closed-loop evaluation
    eval_set: tuple[str, ...] = ()  # overrides of the eval config
    agents: tuple[str, ...] = ("random", "oracle")  # plus one MPC agent per model

    def __post_init__(self):
        check(len(self.models) >= 1, "models", "needs at least one model")
        for name in self.models:
            check(name.replace("-", "").replace("_", "").isalnum(), f"models.{name}", "letters, digits, - and _")


def resolve(path: str) -> Path:
    """A config path as given, else relative to the repository (so the command works from any directory)."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    return ROOT / p


def run(cfg: QuickstartConfig, out, log=print) -> dict:
    from datagen.config import DatagenConfig
    from datagen.runner import generate
    from planners.config import load_config as eval_config
    from planners.evaluate import evaluate
    from worldmodel.config import load_config as wm_config
    from worldmodel.data import load_dataset
    from worldmodel.checkpoint import latest_step
    from worldmodel.evaluate import evaluate_runs
    from worldmodel.train import train

    out = Path(out)
    t_all = time.time()
    times = {}

    def stage(name):
        log(f"\n== {name} ==")
        times[name] = time.time()

    stage("1/4 data (datagen run)")
    dcfg = resolve(cfg.datagen)
    data, heldout = out / "data", out / "data-heldout"
    log(generate(load(DatagenConfig, dcfg, list(cfg.datagen_set)), data).line())
    # the held-out set shares the training overrides (same simulator), then takes its own seed and size
    log(generate(load(DatagenConfig, dcfg, list(cfg.datagen_set) + list(cfg.heldout_set)), heldout).line())

    stage("2/4 world models (worldmodel train)")
    runs = {}
    for name, m in cfg.models.items():
        runs[name] = out / name
        done = latest_step(runs[name])
        if done is not None and done >= m.steps:
            log(f"{name}: reusing {runs[name]} ({done} updates)")
            continue
        wcfg = wm_config(resolve(m.config), list(m.set))
        log(f"{name}: {m.steps} updates of {m.config}")
        train(wcfg, load_dataset(data, wcfg.data.split, wcfg.model.image), runs[name], steps=m.steps)

    stage("3/4 offline tables (worldmodel eval)")
    tables = out / "offline" / "tables.json"
    newest = max((p / "checkpoints").stat().st_mtime for p in runs.values())  # a new checkpoint step dir bumps it
    if tables.exists() and tables.stat().st_mtime >= newest:
        log(f"reusing {tables} (newer than every run)")
    else:
        evaluate_runs([str(p) for p in runs.values()], heldout, out / "offline", split="all", names=list(runs))
    log((out / "offline" / "tables.md").read_text())

    stage("4/4 live closed-loop eval (planners eval)")
    ecfg = eval_config(resolve(cfg.eval), list(cfg.eval_set))
    agents = list(cfg.agents) + [f"{n}={p}" for n, p in runs.items()]
    results = evaluate(ecfg, agents, out / "eval", log=log)

    stages = list(times.values()) + [time.time()]
    log("\n" + ", ".join(f"{n.split(' ', 1)[1].split(' (')[0]} {b - a:.0f} s"
                         for n, a, b in zip(times, stages, stages[1:])))
    log(f"quickstart done in {time.time() - t_all:.0f} s. Outputs under {out}/:")
    for what, path in [("training dataset", data), ("held-out dataset", heldout),
                       *[(f"{n} run (checkpoints, metrics.jsonl)", p) for n, p in runs.items()],
                       ("offline Tables 5.3/5.4", out / "offline" / "tables.md"),
                       ("offline rollout figure", out / "offline" / "rollout.png"),
                       ("live results table", out / "eval" / "results.md"),
                       ("NC per step plot", out / "eval" / "nc_per_step.png"),
                       ("videos (one per agent)", out / "eval" / "videos")]:
        log(f"  {what:<36} {path}")
    return results


def load_config(path=None, overrides=()) -> QuickstartConfig:
    return load(QuickstartConfig, resolve(path) if path else None, overrides)
