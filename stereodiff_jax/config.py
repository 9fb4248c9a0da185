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
    config = module.get_config()
    kept = drop_removed_options(config.to_dict(), f"config file {path}")
    for section, fields in config.items():
        if isinstance(fields, ml_collections.ConfigDict):
            for field in [f for f in fields if f not in kept[section]]:
                del fields[field]
    return config


# Options that were measured, not adopted and then removed from the code (each is described,
# with what it measured, in docs/experiments.md; commit 4385027 is the last that has them).
# A config, checkpoint or weights folder written before still reads when it holds the value
# that is the code's behaviour now; any other value is refused by name. `ANY`: the option
# only parametrised a removed one, so every value reads.
ANY = object()
REMOVED_OPTIONS = {
    ("model", "cond_warp"): False,
    ("model", "cond_dini_extremes"): False,
    ("model", "extreme_radii"): ANY,
    ("model", "residual_base"): "initial",
    ("model", "target"): "disparity",
    ("model", "residual_scale"): ANY,
    ("model", "stop_grad_dini"): False,
    ("model", "condition_grad_scale"): 1.0,
    ("diffusion", "train_sampler_index_fraction"): 0.0,
    ("diffusion", "train_sampler_inputs"): False,
    ("diffusion", "train_sampler_chain"): False,
    ("diffusion", "train_perturb"): ANY,
    ("diffusion", "train_perturb_initial_fraction"): 0.0,
    ("train", "refine_edge_weight"): 0.0,
    ("train", "refine_mse_weight"): 0.0,
    ("train", "refine_stage_steps"): 0,
}
REMOVED_IN = "4385027"


def drop_removed_options(config: dict, where: str) -> dict:
    """A config as a dict, without the removed options it names at the kept behaviour's value
    (a copy); a removed option at another value raises ValueError naming it and `where`."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in config.items()}
    for (section, field), keep in REMOVED_OPTIONS.items():
        sec = out.get(section)
        if not isinstance(sec, dict) or field not in sec:
            continue
        value = sec.pop(field)
        if keep is not ANY and value != keep:
            raise ValueError(
                f"{where}: {section}.{field} = {value!r} is an option that was removed from "
                f"stereodiff-jax (only {keep!r}, the behaviour kept, reads); commit "
                f"{REMOVED_IN} is the last that has it (docs/experiments.md)")
    return out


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
