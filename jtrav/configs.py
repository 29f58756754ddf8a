"""Experiment configs: `experiments/NAME.py[:ARG]` files with `get_config(arg=None)`, plus
`--config.KEY=VALUE` overrides (the big_vision / ml_collections command-line forms)."""

import ast
import difflib
import importlib.util
import math
import pathlib

import ml_collections

from jtrav.errors import ConfigError, ConfigFileError, ConfigKeyError


def load_config(spec: str) -> ml_collections.ConfigDict:
    """'path/to/exp.py' or 'path/to/exp.py:arg' -> get_config(arg), locked against typos."""
    path, _, arg = str(spec).partition(":")
    file = pathlib.Path(path)
    if not file.is_file():
        raise ConfigFileError(f"--config {spec}: no config file {file}")
    module_spec = importlib.util.spec_from_file_location(f"jtrav_config_{file.stem}", file)
    if file.suffix != ".py" or module_spec is None:
        raise ConfigError(f"--config {spec}: expected a Python file (experiments/NAME.py) defining get_config")
    module = importlib.util.module_from_spec(module_spec)
    try:
        module_spec.loader.exec_module(module)
    except SyntaxError as e:  # the user's file: where it is wrong is all they need
        raise ConfigError(f"--config {spec}: {file}:{e.lineno}: {e.msg}") from e
    if not hasattr(module, "get_config"):
        raise ConfigError(f"--config {spec}: {file} must define get_config(arg=None)")
    try:
        config = module.get_config(arg or None)
    except ValueError as e:  # the config's own word on a bad :ARG
        raise ConfigError(f"--config {spec}: {e}") from e
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"--config {spec}: get_config must return an ml_collections.ConfigDict")
    config.lock()
    return config


_BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _kind(t) -> str:
    return {bool: "a boolean (true/false)", int: "an int", float: "a float", str: "a string",
            tuple: "a tuple", list: "a list"}.get(t, f"a {t.__name__}")


def _scalar(text: str, t):
    """`text` as the scalar type t, or ValueError('expected ..., got ...')."""
    if t is bool:
        if text.strip().lower() in _BOOLS:
            return _BOOLS[text.strip().lower()]
    elif t is int:
        try:
            return int(text)
        except ValueError:
            pass
    elif t is float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isnan(value):  # NaN is never a setting; inf may be (a disabled limit)
            return value
    elif t is str:
        return text
    raise ValueError(f"expected {_kind(t)}, got {text!r}")


def _sequence(text: str, current):
    """A tuple/list field: a Python literal such as (1, 2) or [0.1, 0.5]; elements keep the field's
    element type when all of its current elements share one (ints widen to floats)."""
    kind = type(current)
    (elem,) = {type(x) for x in current} if len({type(x) for x in current}) == 1 else {None}
    example = f"{_kind(kind)} such as {tuple(current) if kind is tuple else list(current)!r}"
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        value = [v.strip() for v in text.split(",")] if elem is str else None
    if not isinstance(value, (tuple, list)):
        raise ValueError(f"expected {example}, got {text!r}")
    if elem in (bool, int, float, str):
        out = []
        for x in value:
            if elem is float and isinstance(x, int) and not isinstance(x, bool):
                x = float(x)
            if type(x) is not elem:
                raise ValueError(f"expected {example} ({elem.__name__} elements), got {text!r}")
            out.append(x)
        value = out
    return kind(value)


def _parse_value(text: str, current):
    """A command-line string as the type of the field it replaces; ValueError('expected T, got ...')."""
    if isinstance(current, (ml_collections.ConfigDict, dict)):
        raise ValueError(f"this is a group of fields ({', '.join(sorted(current))}), not a value: "
                         "set one of them, e.g. --config.KEY.FIELD=VALUE")
    if isinstance(current, (bool, int, float, str)):
        return _scalar(text, type(current))
    if isinstance(current, (tuple, list)):
        return _sequence(text, current)
    if current is None:  # no type to go by: a Python literal when it reads as one, else the string
        try:
            return ast.literal_eval(text)
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            return text
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        value = None
    if not isinstance(value, type(current)):
        raise ValueError(f"expected {_kind(type(current))}, got {text!r}")
    return value


# Keys renamed because their old name misled: the old name gets the new one and the reason.
RENAMED = {"stage1.gamma": ("stage1.mm_logit_scale", "it multiplies the multimodal logits, = 1 / temperature")}


def _unknown(key: str, name: str, node) -> ConfigKeyError:
    if key in RENAMED:
        new, why = RENAMED[key]
        return ConfigKeyError(f"--config.{key}: renamed to --config.{new} ({why})")
    fields = sorted(node)
    close = difflib.get_close_matches(name, fields, n=1)
    hint = f"did you mean {close[0]!r}?" if close else f"its fields: {', '.join(fields)}"
    return ConfigKeyError(f"--config.{key}: the config has no field {name!r} ({hint})")


def apply_overrides(config: ml_collections.ConfigDict, overrides: list[str]) -> ml_collections.ConfigDict:
    """Apply ['--config.a.b=VALUE', '--config.c', 'VALUE', ...]. Unknown keys raise ConfigKeyError (a
    KeyError), values that do not read as the field's type ConfigError (a ValueError) naming the key,
    the value and the type expected; then every setting is checked against its range (`check_ranges`)."""
    items, i = [], 0
    while i < len(overrides):
        arg = overrides[i]
        if not arg.startswith("--config."):
            raise ConfigError(f"unrecognised argument {arg!r} (overrides look like --config.KEY=VALUE)")
        if "=" in arg:
            key, value = arg[len("--config."):].split("=", 1)
        elif i + 1 < len(overrides):
            key, value = arg[len("--config."):], overrides[i + 1]
            i += 1
        else:
            raise ConfigError(f"{arg}: missing value (--config.KEY=VALUE)")
        items.append((key, value))
        i += 1
    updates = []  # every override is checked before any is applied
    for key, value in items:
        *parents, leaf = key.split(".")
        node, path = config, []
        for p in parents:
            if not isinstance(node, ml_collections.ConfigDict):
                raise ConfigKeyError(f"--config.{key}: {'.'.join(path)} is a value, not a group of fields")
            if p not in node:
                raise _unknown(key, p, node)
            node = node[p]
            path.append(p)
        if not isinstance(node, ml_collections.ConfigDict):
            raise ConfigKeyError(f"--config.{key}: {'.'.join(path)} is a value, not a group of fields")
        if leaf not in node:
            raise _unknown(key, leaf, node)
        try:
            updates.append((node, leaf, _parse_value(value, node[leaf])))
        except (ValueError, TypeError) as e:
            raise ConfigError(f"--config.{key}={value}: {e}") from e
    for node, leaf, value in updates:
        node[leaf] = value
    check_ranges(config)
    return config


# The range of every numeric setting the code reads, checked once where a config is read
# (`apply_overrides`, which every command line's config passes through): rates, weights,
# temperatures, step counts, sizes. A field a config lacks (or leaves None) is not checked.
_GT0, _GE0, _GE1 = (lambda v: v > 0, "> 0"), (lambda v: v >= 0, ">= 0"), (lambda v: v >= 1, ">= 1")
_UNIT, _BETA, _OPEN = (lambda v: 0 <= v <= 1, "in [0, 1]"), (lambda v: 0 <= v < 1, "in [0, 1)"), \
    (lambda v: 0 < v < 1, "in (0, 1)")
RANGES = {
    **{f"{s}.{k}": r for s in ("stage1", "stage2") for k, r in (
        ("lr", _GT0), ("steps", _GE1), ("warmup_steps", _GE0), ("b1", _BETA), ("b2", _BETA),
        ("final_lr_frac", _UNIT), ("grad_clip", _GT0), ("weight_decay", _GE0))},
    "stage1.temperature": _GT0, "stage1.mm_logit_scale": _GT0, "stage1.w_mask": _UNIT,
    "stage1.lambda_mm": _GE0, "stage1.w_rank": _GE0,
    "vstrong.temperature": _GT0, "vstrong.w_traj": _GE0, "vstrong.w_mask": _GE0,
    "vstrong.n_random": _GE1, "vstrong.min_px": _GE0,
    "sterling.sim": _GE0, "sterling.std": _GE0, "sterling.cov": _GE0, "sterling.eps": _GT0,
    "sterling.w_vpt": _UNIT,
    "model.width": _GE1, "model.depth": _GE1, "model.heads": _GE1, "model.mlp_ratio": _GT0,
    "model.out_dim": _GE1, "model.proprio_hidden": _GE1, "model.head_hidden": _GE1,
    "model.projector_hidden": _GE0, "model.dropout": _BETA,
    "data.batch_size": _GE1, "data.num_threads": _GE1, "data.prefetch": _GE0,
    **{f"data.max_sizes.{k}": _GE1 for k in ("track", "seg", "neg", "mask", "dense")},
    "eval.batch_size": _GE1, "eval.n_boot": _GE1, "eval.unsafe_quantile": _OPEN,
    "eval.q50_bands": _GE1, "eval.num_figures": _GE0, "eval.hazard_width": _GE1,
    **{f"eval.max_sizes.{k}": _GE1 for k in ("track", "seg", "neg", "mask", "dense")},
    "log_every": _GE1, "ckpt_every": _GE1, "keep_checkpoints": _GE1, "num_devices": _GE0,
}  # a seed is any int


def check_ranges(config) -> None:
    """ConfigError naming the first setting outside its range (`RANGES`), e.g.
    `--config.stage1.lr=-1.0: expected a number > 0`."""
    for key, (ok, want) in RANGES.items():
        node = config
        for part in key.split("."):
            node = node.get(part) if isinstance(node, (ml_collections.ConfigDict, dict)) else None
            if node is None:
                break
        if node is None:
            continue
        number = isinstance(node, (int, float)) and not isinstance(node, bool)
        if not number or math.isnan(node) or not ok(node):
            raise ConfigError(f"--config.{key}={node}: expected a number {want}")


