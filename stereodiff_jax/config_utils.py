"""Loading `configs/*.py` files and turning them into the typed pieces the code uses."""

from __future__ import annotations

import importlib.util
import json
import os
import sys

import ml_collections

from stereodiff_jax.models.stereodiffuer import ModelConfig


def packaged_configs_dir() -> str:
    """The folder of the `configs` package installed with stereodiff-jax."""
    import configs

    return os.path.dirname(os.path.abspath(configs.__file__))


def resolve_config_path(value: str) -> str:
    """A config argument -> a file: an existing path as given, else a packaged config named
    by its file name ("small", "small.py" or "configs/small.py"), so the command-line tools
    work from any folder after `pip install`."""
    if os.path.isfile(value):
        return os.path.abspath(value)
    name = os.path.basename(value)
    if not name.endswith(".py"):
        name += ".py"
    try:
        candidate = os.path.join(packaged_configs_dir(), name)
    except ImportError:
        candidate = None
    if candidate and os.path.isfile(candidate) and os.path.dirname(value) in ("", "configs"):
        return candidate
    known = ""
    if candidate:
        known = ", ".join(sorted(os.path.splitext(f)[0] for f in os.listdir(
            os.path.dirname(candidate)) if f.endswith(".py") and not f.startswith("_")))
    raise FileNotFoundError(f"config file {os.path.abspath(value)} does not exist"
                            + (f"; packaged configs: {known}" if known else ""))


def load_config(path: str) -> ml_collections.ConfigDict:
    """Imports a config file (a path, or a packaged config's name) and returns its
    `get_config()`.

    The folder above the file's folder goes on sys.path, so a config may import its parent
    config as `from configs import default`.
    """
    path = resolve_config_path(path)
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


def parse_overrides(items) -> tuple:
    """["a.b=VALUE", ...] -> (("a.b", value), ...); VALUE is a Python literal when it parses
    as one (3, 1e-3, (64, 128), False), else the string itself."""
    import ast

    out = []
    for item in items:
        field, sep, value = item.partition("=")
        if not sep or not field:
            raise ValueError(f"override {item!r} is not FIELD=VALUE")
        try:
            v = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            v = value
        out.append((field, v))
    return tuple(out)


def apply_overrides(config: ml_collections.ConfigDict, overrides) -> None:
    """Sets each ("a.b.c", value) of `overrides` on the config; an unknown field is an error."""
    for field, value in overrides:
        node = config
        *parents, leaf = field.split(".")
        for p in parents:
            node = node[p]
        if leaf not in node:
            raise KeyError(f"override {field}: the config has no such field")
        node[leaf] = value
