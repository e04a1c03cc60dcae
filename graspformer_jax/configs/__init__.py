"""Typed, JAX-free configs: nested frozen dataclasses, named recipes, ``--set`` overrides.

A :class:`TrainConfig` is composed of ``model`` (:class:`DetectorConfig` with its
:class:`SwinConfig` encoder; ``model.py``), ``data`` (:class:`DataConfig` with the online
:class:`Augment`; ``data.py``), ``objective`` (:class:`ObjectiveConfig`; ``objective.py``),
``optim`` (:class:`OptimConfig`; ``optim.py``), ``loop`` (:class:`LoopConfig`) and
``pretrain`` (:class:`PretrainConfig`; both ``train.py``). Choice fields are ``Literal`` types,
checked on creation. JSON and ``--set`` text share one conversion path (``parse.py``); the
recipes are in ``recipes.py``. Importing this package imports neither JAX nor NumPy.
"""

from graspformer_jax.configs.data import Augment, DataConfig
from graspformer_jax.configs.model import (
    DetectorConfig,
    SwinConfig,
    detector_config,
    resolve_model,
    swin_config,
)
from graspformer_jax.configs.objective import LOSS_TERMS, ObjectiveConfig
from graspformer_jax.configs.optim import OptimConfig
from graspformer_jax.configs.parse import (
    apply_override,
    apply_overrides,
    config_diff,
    config_from_json,
    config_to_json,
    format_config,
    from_dict,
    from_jsonable,
    load_config,
    save_config,
    to_dict,
    valid_keys,
    value_from_text,
)
from graspformer_jax.configs.recipes import RECIPES, build_config, get_recipe
from graspformer_jax.configs.train import LoopConfig, PretrainConfig, TrainConfig
from graspformer_jax.errors import ConfigError

__all__ = [
    "LOSS_TERMS", "RECIPES", "Augment", "ConfigError", "DataConfig", "DetectorConfig",
    "LoopConfig", "ObjectiveConfig", "OptimConfig", "PretrainConfig", "SwinConfig",
    "TrainConfig", "apply_override", "apply_overrides", "build_config", "config_diff",
    "config_from_json", "config_to_json", "detector_config", "format_config", "from_dict",
    "from_jsonable", "get_recipe", "load_config", "resolve_model", "save_config", "swin_config",
    "to_dict", "valid_keys", "value_from_text",
]
