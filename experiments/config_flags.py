"""absl flags generated from ``mimoq_jax.config.Config``: every field is a flag, with the
field's own default, so the dataclass stays the one source of truth for settings.

A few fields keep the short spellings the README has always used (``--K``, ``--hidden``,
``--actor_hidden``); a field in the per-dataset presets (``config.PRESETS``) defaults to
the preset. A new field added to ``Config`` becomes a flag with no edit here.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Literal

from absl import flags

from mimoq_jax.config import Config
from mimoq_jax.errors import UserError

# Field -> flag name where they differ.
FLAG_NAMES = {"num_members": "K", "hidden_dims": "hidden",
              "actor_hidden_dims": "actor_hidden"}

HELP = {
    "algo": "algorithm (see mimoq_jax.algorithms)",
    "num_members": "ensemble members K",
    "batching": "members see the whole batch (tile) or K sub-batches (split)",
    "hidden_dims": "critic hidden sizes",
    "actor_hidden_dims": "actor hidden sizes",
    "beta": "weight of log pi(a|s) of dataset actions in the actor loss",
    "policy_freq": "critic steps per actor + temperature step",
    "entropy_bonus": "keep -alpha log pi(a'|s') in the critic target "
                     "(--no_entropy_bonus drops it)",
    "target_entropy_scale": "target entropy = -scale * |A|",
    "argmin_backward": "actor gradient through the arg-min head only",
    "tau": "Polyak rate of the target critic",
    "action_clip_eps": "dataset actions clipped into (-1+eps, 1-eps) before atanh",
    "bc_term": "what beta weighs: likelihood (log pi(a|s), the paper's) or squashed_mean "
               "(-||a - tanh(mean)||^2 / 2, not in the paper)",
    "target_action_std": "a probe: std of the target's a' draw as a fraction of the "
                         "policy's (1: a' ~ pi, the paper's; 0: the policy's mode)",
}


def flag_name(field: str) -> str:
    return FLAG_NAMES.get(field, field)


def _base_type(tp: Any) -> Any:
    """``X | None`` -> ``X``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 else str
    return tp


def define_config_flags(skip: tuple[str, ...] = ()) -> dict[str, str]:
    """Define one flag per ``Config`` field (except ``skip``); returns field -> flag."""
    hints = typing.get_type_hints(Config)
    names = {}
    for field in dataclasses.fields(Config):
        if field.name in skip:
            continue
        name, tp = flag_name(field.name), _base_type(hints[field.name])
        default = field.default
        help_ = HELP.get(field.name, field.name.replace("_", " "))
        help_ += "; when not given, the --algo preset for the dataset may set it"
        if typing.get_origin(tp) is Literal:
            flags.DEFINE_enum(name, default, [str(a) for a in typing.get_args(tp)], help_)
        elif tp is bool:
            flags.DEFINE_bool(name, default, help_)
        elif tp is int:
            flags.DEFINE_integer(name, default, help_)
        elif tp is float:
            flags.DEFINE_float(name, default, help_)
        elif typing.get_origin(tp) is tuple:
            flags.DEFINE_list(name, None if default is None else [str(v) for v in default],
                              help_ + " (comma-separated)")
        else:
            flags.DEFINE_string(name, None if default is None else str(default), help_)
        names[field.name] = name
    return names


def parse_ints(flag: str, values: list[str] | tuple) -> tuple[int, ...]:
    """``["256", "256"]`` -> ``(256, 256)``; a ``UserError`` naming the flag otherwise."""
    try:
        return tuple(int(v) for v in values)
    except (TypeError, ValueError):
        raise UserError(f"--{flag}: expected comma-separated integers, got "
                        f"{','.join(map(str, values))!r}") from None


def parse_floats(flag: str, values: list[str]) -> list[float]:
    """``["0", "1e-3"]`` -> ``[0.0, 0.001]``; a ``UserError`` naming the flag for a value
    that is not a finite number (a NaN point would only show up as a diverged agent)."""
    try:
        floats = [float(v) for v in values]
    except (TypeError, ValueError):
        floats = None
    if floats is None or not all(math.isfinite(v) for v in floats):
        raise UserError(f"--{flag}: expected comma-separated finite numbers, got "
                        f"{','.join(map(str, values))!r}")
    return floats


def parse_positive_ints(flag: str, values: list[str] | tuple) -> tuple[int, ...]:
    """``parse_ints``, each value >= 1 (``--sweep_K=0,2`` is refused as ``--K=0`` is)."""
    ints = parse_ints(flag, values)
    if not ints:
        raise UserError(f"--{flag}: empty; give one or more values")
    if min(ints) < 1:
        raise UserError(f"--{flag}: every value must be >= 1, got "
                        f"{','.join(map(str, values))!r}")
    return ints


def given(values: flags.FlagValues, name: str) -> bool:
    """Whether the user gave ``--name`` (as opposed to its default)."""
    return bool(values[name].present)


def config_from_flags(values: flags.FlagValues, names: dict[str, str],
                      *layers: dict[str, Any]) -> Config:
    """A validated ``Config``: flags the user gave, over ``layers`` (later ones win: the
    preset, then a program's own), over the fields' defaults."""
    hints = typing.get_type_hints(Config)
    kwargs: dict[str, Any] = {}
    for field, name in names.items():
        value = values[name].value
        if not given(values, name):
            for layer in layers:
                value = layer.get(field, value)
        if typing.get_origin(_base_type(hints[field])) is tuple:
            value = parse_ints(name, value)
        kwargs[field] = value
    try:
        cfg = Config(**kwargs)
        cfg.validate()
    except (ValueError, TypeError) as e:
        raise UserError(str(e)) from None
    return cfg


def accept_no_underscore(argv: list[str], bool_flags: list[str]) -> list[str]:
    """``--no_<flag>`` as a spelling of absl's ``--no<flag>`` for boolean flags."""
    out = []
    for a in argv:
        for name in bool_flags:
            if a == f"--no_{name}":
                a = f"--no{name}"
        out.append(a)
    return out


def bool_flag_names(names: dict[str, str]) -> list[str]:
    hints = typing.get_type_hints(Config)
    return [flag for field, flag in names.items() if _base_type(hints[field]) is bool]
