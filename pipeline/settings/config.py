"""Typed-enough configuration: YAML defaults in configs/, --set overrides, a stable hash."""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

from pipeline.settings.config_schema import ConfigError, check_config, check_value
from pipeline.settings.resources import CONFIG_DIR


def load_config(dataset: str, path: str | None = None, overrides: tuple[str, ...] = ()) -> dict:
    """The dataset's default config (or ``path``) with ``key.sub=value`` overrides applied.

    A config file and every override are checked against the dataset's built-in defaults (the
    schema: pipeline.settings.config_schema): unknown keys, wrong types and values out of range are refused
    with the file or the ``--set`` at fault named."""
    default = read_config_file(CONFIG_DIR / f"{dataset}.yaml")
    if path:
        path = config_file(path, str(Path(dataset).parent))
    config = read_config_file(path) if path else copy.deepcopy(default)
    if path:
        check_config(config, default, str(path))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value (e.g. pano.height=256)")
        key, value = item.split("=", 1)
        value = parse_value(value)
        check_value(key, value, default, f"--set {item}")
        set_key(config, key, value)
    return config


def config_file(name_or_path: str | Path, folder: str = ".") -> Path:
    """A ``--config`` value: an existing file, else a shipped config by name (``vigor-fg2``; for
    training ``tiny`` or ``train/tiny``: ``configs/[<folder>/]<name>.yaml``, in the checkout or the
    wheel); a ConfigError names what exists."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    name = str(name_or_path).removesuffix(".yaml")
    for shipped in (CONFIG_DIR / folder / f"{name}.yaml", CONFIG_DIR / f"{name}.yaml"):
        if ".." not in name and shipped.is_file():
            return shipped
    names = sorted(str(p.relative_to(CONFIG_DIR).with_suffix("")) for p in CONFIG_DIR.rglob("*.yaml"))
    raise ConfigError(f"{name_or_path}: no such config file, and no shipped config of that name "
                      f"(shipped: {', '.join(names)})")


def config_chain(name_or_path: str | Path, folder: str = ".") -> list[Path]:
    """A config file and the files it extends, the file itself first."""
    chain = [config_file(name_or_path, folder)]
    while parent := (yaml.safe_load(chain[-1].read_text()) or {}).get("extends"):
        chain.append(CONFIG_DIR / f"{parent}.yaml")
    return chain


def parse_value(text: str):
    """An override's value as YAML, except that ``2e-3`` is a number (YAML 1.1 reads it as a string)."""
    value = yaml.safe_load(text)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    return value


def read_config_file(source: Path) -> dict:
    """A YAML config; ``extends: NAME`` merges it over configs/NAME.yaml."""
    if not source.is_file():
        raise ConfigError(f"{source}: config file not found")
    config = yaml.safe_load(source.read_text()) or {}
    parent = config.pop("extends", None)
    return _merge(read_config_file(CONFIG_DIR / f"{parent}.yaml"), config) if parent else config


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def set_key(config: dict, dotted: str, value) -> None:
    """Set ``a.b.c`` (a key the schema knows: :func:`check_value` first)."""
    node = config
    *parents, last = dotted.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[last] = value
