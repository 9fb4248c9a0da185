"""Loading `configs/*.py` files and turning them into the typed pieces the code uses."""

from __future__ import annotations

import importlib.util
import json
import os
import sys

import ml_collections

from stereodiff_jax.models.stereodiffuer import ModelConfig


def load_config(path: str) -> ml_collections.ConfigDict:
    """Imports a config file by path and returns its `get_config()`.

    The folder above the file's folder goes on sys.path, so a config may import its parent
    config as `from configs import default`.
    """
    path = os.path.abspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"config file {path} does not exist")
    root = os.path.dirname(os.path.dirname(path))
    if root not in sys.path:
        sys.path.insert(0, root)
    name = "_stereodiff_config_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"config file {path} defines no get_config()")
    return module.get_config()


def model_config(config: ml_collections.ConfigDict) -> ModelConfig:
    """The hashable architecture description of a config."""
    return ModelConfig.from_dict(config.model.to_dict())


def config_to_json(config: ml_collections.ConfigDict) -> str:
    return json.dumps(config.to_dict(), sort_keys=True, default=list)
