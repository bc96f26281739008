"""The ``key=value`` command line of every recipe: dotted keys into nested dataclass configs.

A recipe's config is a tree of dataclasses (``TrainConfig.model.transformer``, ...); an
argument ``model.transformer.copy_logit=6`` walks the tree by field names and sets the leaf,
converted to the type its annotation states (``bool``, ``int``, ``float``, ``str``,
``tuple[int, ...]``). ``preset=NAME`` picks the starting config and is applied first,
whatever its position; every other key then overrides one leaf. After the overrides each
dataclass of the tree is rebuilt from its fields, innermost first, so that the checks (and
the fields synced from others) of every ``__post_init__`` see the final values.

Why our own parser rather than ``tyro`` or Hydra: the recipes take TorchRL-recipe-style
``key=value`` arguments and named presets built by classmethods, which neither gives without
adapters (tyro parses ``--model.transformer.copy-logit 6`` flags; Hydra brings YAML config
groups, a working-directory layout and OmegaConf). What is needed here is the walk above
plus five conversions, about 150 lines with no dependency, and errors that name the bad key
with its closest valid spelling.

Examples:
    >>> from coco_rl.models import WorldModelConfig
    >>> presets = {"tiny": WorldModelConfig.preset, "small": lambda: WorldModelConfig.preset("small")}
    >>> cfg = parse(["transformer.copy_logit=6", "preset=small", "transformer.bias=yes",
    ...              "tokenizer.levels=8,8,5,5"], presets, default="tiny")
    >>> cfg.transformer.n_layer, cfg.transformer.copy_logit, cfg.transformer.bias, cfg.tokenizer.levels
    (6, 6.0, True, (8, 8, 5, 5))
    >>> cfg.transformer.vocab_size        # synced from the tokenizer by WorldModelConfig's rebuild
    1600
    >>> flatten(cfg)["transformer.n_embd"], "transformer.n_embd" in option_names(cfg)
    (256, True)
    >>> parse(["transformer.copy_logits=1"], presets, default="tiny")
    Traceback (most recent call last):
    ...
    ValueError: unknown option 'transformer.copy_logits' (did you mean 'transformer.copy_logit'?); options are: ...
    >>> parse(["tokenizer=2"], presets, default="tiny")
    Traceback (most recent call last):
    ...
    ValueError: option tokenizer=2: tokenizer is a group of options; set one of tokenizer.image_size, ...
    >>> parse(["transformer.n_layer=ten"], presets, default="tiny")
    Traceback (most recent call last):
    ...
    ValueError: option transformer.n_layer='ten': expected int
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from typing import Any, Callable, Mapping, Sequence

__all__ = ["split_pairs", "convert", "apply_overrides", "set_options", "preset_config", "parse", "flatten",
           "option_names", "rebuild", "flatten_dict"]

_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def split_pairs(argv: Sequence[str]) -> list[tuple[str, str]]:
    """``["key=value", ...]`` -> ``[(key, value), ...]`` (a leading ``--`` and dashes in names tolerated)."""
    pairs = []
    for arg in argv:
        if "=" not in arg:
            raise ValueError(f"arguments are key=value, got {arg!r}")
        key, value = arg.split("=", 1)
        pairs.append((key.strip().lstrip("-").replace("-", "_"), value.strip()))
    return pairs


def convert(name: str, raw: str, kind) -> Any:
    """The string ``raw`` of option ``name`` as the type ``kind`` (an annotation).

    Examples:
        >>> convert("x", "off", bool), convert("x", "3", int), convert("x", "(2, 3)", tuple[int, ...])
        (False, 3, (2, 3))
        >>> convert("x", "maybe", bool)
        Traceback (most recent call last):
        ...
        ValueError: option x='maybe': expected true or false (or 1/0, yes/no, on/off)
    """
    if kind is bool:
        low = raw.lower()
        if low in _TRUE or low in _FALSE:
            return low in _TRUE
        raise ValueError(f"option {name}={raw!r}: expected true or false (or 1/0, yes/no, on/off)")
    if typing.get_origin(kind) is tuple:
        args = typing.get_args(kind)
        items = [s.strip() for s in raw.strip().strip("()[]").split(",") if s.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(name, s, args[0]) for s in items)
        if len(items) != len(args):
            raise ValueError(f"option {name}={raw!r}: expected {len(args)} comma-separated values")
        return tuple(convert(name, s, a) for s, a in zip(items, args))
    if kind in (int, float, str):
        try:
            return kind(raw)
        except ValueError:
            raise ValueError(f"option {name}={raw!r}: expected {kind.__name__}") from None
    raise TypeError(f"option {name}: no conversion from a string to {kind!r}")


def _fields(obj) -> dict[str, Any]:
    """``{field name: annotation}`` of the dataclass instance ``obj`` (its ``init`` fields)."""
    hints = typing.get_type_hints(type(obj))
    return {f.name: hints[f.name] for f in dataclasses.fields(obj) if f.init}


def option_names(cfg, prefix: str = "") -> list[str]:
    """Every settable dotted key of the config tree ``cfg``, in field order (the keys of :func:`flatten`)."""
    return list(flatten(cfg, prefix))


def _unknown(key: str, valid: list[str]) -> ValueError:
    last = key.rsplit(".", 1)[-1]
    close = [v for v in valid if v.rsplit(".", 1)[-1] == last] or difflib.get_close_matches(key, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ValueError(f"unknown option {key!r}{hint}; options are: {', '.join(valid)}")


def _set(cfg, key: str, value: Any, fixed: Mapping[str, str]) -> None:
    if key in fixed:
        raise ValueError(f"option {key} is not set directly: {fixed[key]}")
    *path, leaf = key.split(".")
    node = cfg
    for part in path:
        child = getattr(node, part, None) if part in _fields(node) else None
        if not dataclasses.is_dataclass(child):
            raise _unknown(key, option_names(cfg))
        node = child
    kinds = _fields(node)
    if leaf not in kinds:
        raise _unknown(key, option_names(cfg))
    if dataclasses.is_dataclass(getattr(node, leaf)):
        members = ", ".join(option_names(getattr(node, leaf), f"{key}."))
        raise ValueError(f"option {key}={value}: {key} is a group of options; set one of {members}")
    setattr(node, leaf, convert(key, value, kinds[leaf]) if isinstance(value, str) else value)


def rebuild(cfg):
    """A copy of the config tree ``cfg`` with every dataclass constructed anew from its fields,
    innermost first: their ``__post_init__`` checks run on the values set since."""
    if not dataclasses.is_dataclass(cfg):
        return cfg
    return type(cfg)(**{name: rebuild(getattr(cfg, name)) for name in _fields(cfg)})


def apply_overrides(cfg, pairs: Sequence[tuple[str, Any]], skip: tuple[str, ...] = ("preset",),
                    fixed: Mapping[str, str] | None = None):
    """Set the leaves of the config tree ``cfg`` from ``(dotted key, value)`` pairs (a string
    value is converted by the leaf's annotation, any other is set as it is), then
    :func:`rebuild` it. ``fixed`` maps keys that other options determine to the reason
    (setting one is an error that says so); keys in ``skip`` are ignored. A root config with a
    ``sync()`` method sets its derived fields there, before the rebuild checks them."""
    for key, value in pairs:
        if key not in skip:
            _set(cfg, key, value, fixed or {})
    if hasattr(cfg, "sync"):
        cfg.sync()
    return rebuild(cfg)


def set_options(cfg, options: Mapping[str, Any]):
    """:func:`apply_overrides` from a ``{dotted key: value}`` mapping, on a copy of ``cfg``.

    Examples:
        >>> from coco_rl.models import WorldModelConfig
        >>> c = set_options(WorldModelConfig.preset("tiny"), {"transformer.decoding": "token"})
        >>> c.transformer.decoding, WorldModelConfig.preset("tiny").transformer.decoding
        ('token', 'frame')
    """
    return apply_overrides(rebuild(cfg), list(options.items()), skip=())


def preset_config(pairs: Sequence[tuple[str, str]], presets: Mapping[str, Callable[[], Any]], default: str = "cpu"):
    """The config of the ``preset=`` among ``pairs`` (``default`` without one), built by
    ``presets[name]()``; an unknown name is an error listing the presets."""
    preset = dict(pairs).get("preset", default)
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; presets are {sorted(presets)}")
    return presets[preset]()


def parse(argv: Sequence[str], presets: Mapping[str, Callable[[], Any]], default: str = "cpu",
          fixed: Mapping[str, str] | None = None):
    """``["key=value", ...]`` -> the config of ``preset=`` (``default`` without one) with the
    other keys set, rebuilt (see the module docstring)."""
    pairs = split_pairs(argv)
    return apply_overrides(preset_config(pairs, presets, default), pairs, fixed=fixed)


def flatten_dict(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{dotted key: value}`` of a nested mapping, such as a config tree written to JSON
    (whose tuples came back as lists: they are tuples again).

    Examples:
        >>> flatten_dict({"steps": 3, "model": {"tokenizer": {"levels": [8, 5]}}})
        {'steps': 3, 'model.tokenizer.levels': (8, 5)}
    """
    out = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(flatten_dict(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = tuple(value) if isinstance(value, list) else value
    return out


def flatten(cfg, prefix: str = "") -> dict[str, Any]:
    """``{dotted key: value}`` of every leaf of the config tree ``cfg`` (records, comparisons)."""
    out = {}
    for name in _fields(cfg):
        value = getattr(cfg, name)
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, f"{prefix}{name}."))
        else:
            out[prefix + name] = value
    return out
