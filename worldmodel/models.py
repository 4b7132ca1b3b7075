"""Build a world model from its config and tabulate its parameters."""

from __future__ import annotations

from flax import nnx

from worldmodel.base import WorldModel
from worldmodel.config import ModelConfig
from worldmodel.layers import count_params
from worldmodel.rssm import RSSM
from worldmodel.tssm import TSSM

MODELS = {"rssm": RSSM, "tssm": TSSM}


def build_model(cfg: ModelConfig, seed: int = 0) -> WorldModel:
    """A freshly initialised model (parameters drawn from ``seed``)."""
    return MODELS[cfg.kind](cfg, rngs=nnx.Rngs(seed))


def abstract_model(cfg: ModelConfig) -> WorldModel:
    """Shapes-only model (no memory, no compute): for parameter counts of full-size models."""
    return nnx.eval_shape(lambda: build_model(cfg))


def param_table(model: WorldModel) -> dict[str, int]:
    """Parameter counts by module group, with ``transition`` and ``total`` sums (Table 3.1's rows)."""
    rows = {name: sum(count_params(m) for m in mods) for name, mods in model.param_groups().items()}
    table: dict[str, int] = {}
    for name, n in rows.items():
        # Insert each parent sum ("transition", "transition.transformer") before its first child.
        parts = name.split(".")
        for i in range(1, len(parts)):
            parent = ".".join(parts[:i])
            if parent not in table:
                table[parent] = sum(v for k, v in rows.items() if k.startswith(parent + "."))
        table[name] = n
    table["total"] = count_params(model)
    grouped = sum(rows.values())
    if grouped != table["total"]:
        raise AssertionError(f"parameter groups cover {grouped} of {table['total']} parameters")
    return table


def format_table(table: dict[str, int]) -> str:
    width = max(len(k) for k in table)
    return "\n".join(f"{k:<{width}}  {v:>12,}" for k, v in table.items())
