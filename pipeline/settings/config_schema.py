"""The configuration's schema: the built-in defaults give each key and its type, ``RULES`` the ranges.

The same check serves ``--config`` files and ``--set`` overrides:
- a key the defaults do not have is refused, with the closest known key suggested;
- a value must have its default's type: booleans are booleans, integers integers (a float default
  takes an integer too), strings strings, lists lists, sections sections; a default of ``auto``
  takes a string (``auto``, a split name) or an integer >= 0 (``model.ffn_dim: 0`` is twice d_model); ``null``
  takes a string, a number or ``null``;
- every number is finite (no NaN, no infinity), in lists too;
- ``RULES`` bound the keys whose range matters to the bytes written (sizes, GSD, fractions).
"""

from __future__ import annotations

import difflib
import math

from viewbridge.errors import UserError
from viewbridge.model.config import CHOICES as MODEL_CHOICES


class ConfigError(UserError):
    pass


def _at_least(low: float):
    return lambda v: v >= low, f"a number >= {low}"


def _positive():
    return lambda v: v > 0, "a number > 0"


def _between(low: float, high: float, high_open: bool = False):
    if high_open:
        return lambda v: low <= v < high, f"a number in [{low}, {high})"
    return lambda v: low <= v <= high, f"a number in [{low}, {high}]"


RULES = {
    "shard_size": _at_least(1),
    "shard_bytes": _at_least(4096),
    "val_fraction": _between(0, 1, high_open=True),
    "max_error_rate": _between(0, 1),
    "pano.height": _at_least(1), "pano.width": _at_least(1), "pano.jpeg_quality": _between(1, 100),
    "sat.size": _at_least(1), "sat.gsd": _positive(), "sat.jpeg_quality": _between(1, 100),
    "sat.png_level": _between(0, 9), "sat.split_shift_px": _at_least(0),
    "source_sizes.pano": _at_least(1), "source_sizes.sat": _at_least(1), "source_sizes.depth": _at_least(1),
    "dinov2.pano_input": _at_least(14), "dinov2.sat_input": _at_least(14), "dinov2.batch_size": _at_least(1),
    "height.size": _at_least(1), "height.bev_n": _at_least(1), "height.bev_extent_m": _positive(),
    "height.layers": _at_least(1), "height.batch_size": _at_least(1), "height.top_m": _positive(),
    "height.metres_per_unit": _positive(),
    "max_distance_m": _positive(),
    "model.bev_n": _at_least(1), "model.extent_m": _positive(), "model.heights": _at_least(1),
    "model.layers": _at_least(1), "model.heads": _at_least(1), "model.matches": _at_least(1),
    "train.epochs": _at_least(0), "train.lr": _at_least(0), "train.weight_decay": _at_least(0),
    "train.checkpoint_every": _at_least(0), "train.max_steps": _at_least(1),
    "stream.batch_size": _at_least(1), "stream.num_workers": _at_least(0), "stream.decode_threads": _at_least(1),
    "stream.shuffle_buffer": _at_least(1),
}
# string keys with a fixed set of values (a typo gets the closest one suggested)
CHOICES = {
    "sat.codec": ("png", "jpg"), "sat.png_strategy": ("default", "rle", "filtered"), "sat.fit": ("gsd", "tile"),
    "sat.fill": ("pad", "mosaic"), "depth_format": ("dressd", "png16_mm", "npy_m"),
    "valid_distance": ("horizontal", "3d"), "dinov2.normalize": ("none", "imagenet"),
    "dinov2.dtype": ("float16", "int8"), "height.scale_rule": ("range", "per_unit"),
    "train.lr_schedule": ("constant", "cosine"), "train.match_anchors": ("matches", "uniform"),
    "stream.dequantize": ("device", "cpu"), "backbone.source": ("cached", "online"),
    "backbone.normalize": ("none", "imagenet"),
    **{f"model.{key}": values for key, values in MODEL_CHOICES.items()},
}
NUMBER_OR_STRING = frozenset({"stream.orientation"})  # "known", "unknown" or a limit in degrees


def _suggest(key: str, known) -> str:
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def _numbers(value) -> list:
    items = value if isinstance(value, list) else [value]
    return [v for v in items if isinstance(v, (int, float)) and not isinstance(v, bool)]


def _type_problem(dotted: str, value, default) -> str | None:
    """What is wrong with the type of ``value`` for a key whose default is ``default``, or None."""
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "true or false"
    if default == "auto":
        return None if isinstance(value, str) or (is_int and value >= 0) else "'auto', a name or an integer >= 0"
    if dotted in NUMBER_OR_STRING:
        return None if isinstance(value, (str, int, float)) and not isinstance(value, bool) else "a string or a number"
    if isinstance(default, int):
        return None if is_int else "an integer"
    if isinstance(default, float):
        return None if is_int or isinstance(value, float) else "a number"
    if isinstance(default, str):
        return None if isinstance(value, str) else "a string"
    if isinstance(default, list):
        return None if isinstance(value, list) else "a list"
    if default is None:
        return None if value is None or isinstance(value, (str, int, float)) else "a string, a number or null"
    return None


def check_value(dotted: str, value, schema: dict, where: str) -> None:
    """Refuse ``dotted = value`` unless the schema (the defaults) knows the key and the value fits."""
    node = schema
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, dict):
            raise ConfigError(f"{where}: {'.'.join(parts[:i])!r} is a value, not a section of the config")
        if part not in node:
            section = ".".join(parts[:i]) or "the config"
            raise ConfigError(f"{where}: unknown key {part!r} in {section}{_suggest(part, node)} "
                              f"(known: {', '.join(node)})")
        node = node[part]
    if isinstance(node, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: {dotted} is a section of the config; set one of its keys "
                              f"({', '.join(node)})")
        check_config(value, schema, where, f"{dotted}.")
        return
    problem = _type_problem(dotted, value, node)
    if problem is None and any(not math.isfinite(v) for v in _numbers(value)):
        problem = "a finite number"
    if problem is None and dotted in CHOICES and value not in CHOICES[dotted]:
        problem = f"one of {', '.join(CHOICES[dotted])}{_suggest(str(value), CHOICES[dotted])}"
    if problem is None and dotted in RULES and _numbers(value):
        test, expected = RULES[dotted]
        if not all(test(v) for v in _numbers(value)):
            problem = expected
    if problem:
        raise ConfigError(f"{where}: {dotted} = {value!r}: expected {problem}")


def check_config(config: dict, schema: dict, where: str, prefix: str = "") -> None:
    """Check every key of a config (file or section) against the schema."""
    for key, value in config.items():
        check_value(f"{prefix}{key}", value, schema, where)
