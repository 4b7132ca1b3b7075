"""World models for cloth (RSSM and TSSM) behind one interface: observe, imagine, decode, reward.

See docs/worldmodel.md. The planner needs only :func:`load_model` and the model's four methods.
"""

from worldmodel.checkpoint import load_model
from worldmodel.config import WorldModelConfig, load_config
from worldmodel.models import abstract_model, build_model, param_table

__all__ = ["WorldModelConfig", "abstract_model", "build_model", "load_config", "load_model", "param_table"]
