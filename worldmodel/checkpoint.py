"""Orbax checkpoints of a run, each holding the full config next to the weights.

Layout of a run directory::

    RUN/config.yaml              the run's full config (for people)
    RUN/metrics.jsonl            one JSON object per logged step
    RUN/checkpoints/<step>/state   params, optimiser state, counters (orbax)
    RUN/checkpoints/<step>/config  the full config as JSON (what load_model reads)

:func:`load_model` rebuilds a model from a run directory or one step directory alone.
"""

from __future__ import annotations

import dataclasses

from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from worldmodel.config import WorldModelConfig, config_from_dict, to_dict
from worldmodel.models import abstract_model


class CheckpointError(RuntimeError):
    """No checkpoint where one was expected, or one that would hold non-finite values."""


def manager(run_dir, keep: int = 3) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    return ocp.CheckpointManager(Path(run_dir).absolute() / "checkpoints", options=opts,
                                 item_names=("state", "config"))


def all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree)
               if np.issubdtype(np.asarray(x).dtype, np.inexact))


def save(mgr: ocp.CheckpointManager, step: int, state, cfg: WorldModelConfig) -> None:
    """Save ``state`` (a pytree) and the config; refuses to write non-finite parameters."""
    if not all_finite(state):
        raise CheckpointError(f"step {step}: state holds NaN/Inf values; checkpoint not written")
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           config=ocp.args.JsonSave(to_dict(cfg))))
    mgr.wait_until_finished()


def restore(mgr: ocp.CheckpointManager, template, step: int | None = None):
    """Restore the state at ``step`` (latest if None) into the structure of ``template``."""
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise CheckpointError(f"no checkpoint in {mgr.directory}")
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
    out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    return step, out["state"]


def _locate(path) -> tuple[Path, int | None]:
    """(checkpoints dir, step) for a run dir, its checkpoints dir, or one step dir."""
    path = Path(path).absolute()
    if (path / "checkpoints").is_dir():
        return path / "checkpoints", None
    if (path / "config").exists() and (path / "state").exists() and path.name.isdigit():
        return path.parent, int(path.name)
    if path.is_dir() and any(p.name.isdigit() for p in path.iterdir()):
        return path, None
    raise CheckpointError(f"{path}: not a run directory or checkpoint")


def _open(path, step: int | None):
    ckdir, at = _locate(path)
    mgr = ocp.CheckpointManager(ckdir, item_names=("state", "config"))
    step = step if step is not None else (at if at is not None else mgr.latest_step())
    if step is None:
        raise CheckpointError(f"no checkpoint in {ckdir}")
    return mgr, step


def latest_step(run_dir) -> int | None:
    """The newest checkpointed step of a run directory (None when it has none)."""
    ckdir = Path(run_dir).absolute() / "checkpoints"
    if not ckdir.is_dir():
        return None
    return ocp.CheckpointManager(ckdir, item_names=("state", "config")).latest_step()


def read_config(path, step: int | None = None) -> WorldModelConfig:
    """The full config saved with a checkpoint."""
    mgr, step = _open(path, step)
    raw = mgr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
    return config_from_dict(raw)


def load_model(path, step: int | None = None, **precision):
    """(model, config, step) rebuilt from a checkpoint directory alone (config read from the checkpoint);
    ``precision`` (``compute_dtype``, ``activation_dtype``) overrides the saved model config's (parameters are
    float32 either way)."""
    mgr, step = _open(path, step)
    cfg = read_config(path, step)
    if precision:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **precision))
    model = abstract_model(cfg.model)
    graphdef, params = nnx.split(model, nnx.Param)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, params)
    # Restore only the parameters out of the saved train state (the optimiser state is skipped).
    restored = mgr.restore(step, args=ocp.args.Composite(
        state=ocp.args.PyTreeRestore(item={"params": abstract}, partial_restore=True)))
    return nnx.merge(graphdef, restored["state"]["params"]), cfg, step
