"""Typed configuration blocks shared by the SAC-family methods, and dotted overrides.

Configs are frozen dataclasses: validated in ``__post_init__`` (which raises, never
mutates) and changed only through `with_overrides`, which refuses unknown keys.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from dataclasses import dataclass
from typing import Any

from metacard.core.types import DataSpec


def check(condition: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``condition``: the one way configs refuse values."""
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class NetConfig:
    hidden: tuple[int, ...] = (300, 300, 300)
    """Hidden widths of the policy, critic and value networks (PEARL: 3 × 300)."""
    lr: float = 3e-4
    """Adam learning rate of every network (PEARL: 3e-4)."""

    def __post_init__(self) -> None:
        check(
            len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
            f"net.hidden must be positive widths, got {self.hidden}",
        )
        check(0 < self.lr < 1, f"net.lr must be in (0, 1), got {self.lr}")


@dataclass(frozen=True)
class EncoderConfig:
    latent_dim: int = 5
    """Size of z (PEARL: 5); 0 means no task inference (the memoryless `sac` reference row)."""
    hidden: tuple[int, ...] = (200, 200, 200)
    """Per-transition encoder MLP widths (PEARL: 3 × 200)."""
    information_bottleneck: bool = True
    """Gaussian posterior with a KL to N(0, I); False gives a deterministic mean embedding."""
    use_next_obs: bool = False
    """Context transitions include s' (PEARL: only for the rand-params tasks)."""
    kl_weight: float = 0.1
    """Weight of Σ_tasks KL(q(z|c) ‖ N(0, I)) (PEARL's kl_lambda; MetaCARD's α, Eq. 15)."""

    def __post_init__(self) -> None:
        check(self.latent_dim >= 0, f"encoder.latent_dim must be >= 0, got {self.latent_dim}")
        check(
            self.latent_dim > 0 or not self.information_bottleneck,
            "encoder.latent_dim = 0 (no task inference) needs encoder.information_bottleneck = false",
        )
        check(all(h >= 1 for h in self.hidden), f"encoder.hidden must be positive widths, got {self.hidden}")
        check(self.kl_weight >= 0, f"encoder.kl_weight must be >= 0, got {self.kl_weight}")


@dataclass(frozen=True)
class SACConfig:
    discount: float = 0.99
    """γ."""
    tau: float = 0.005
    """Polyak rate of the target networks."""
    reward_scale: float = 5.0
    """Multiplies rewards in the Bellman target; with α = 1 it sets the effective temperature (PEARL)."""
    policy_mean_reg: float = 1e-3
    policy_std_reg: float = 1e-3
    learn_temperature: bool = False
    """SAC v2 automatic entropy tuning of the actor's temperature α_SAC (PEARL/oyster: off, α_SAC = 1)."""
    init_temperature: float = 1.0
    """Initial (or, without tuning, fixed) α_SAC."""
    target_entropy: float | None = None
    """Entropy target of the temperature loss in nats; None means −|A| (Haarnoja et al. 2018b)."""
    temperature_lr: float = 3e-4

    def __post_init__(self) -> None:
        check(0 <= self.discount < 1, f"sac.discount must be in [0, 1), got {self.discount}")
        check(self.init_temperature > 0, f"sac.init_temperature must be > 0, got {self.init_temperature}")
        check(0 < self.temperature_lr < 1, f"sac.temperature_lr must be in (0, 1), got {self.temperature_lr}")
        check(0 < self.tau <= 1, f"sac.tau must be in (0, 1], got {self.tau}")
        check(self.reward_scale > 0, f"sac.reward_scale must be > 0, got {self.reward_scale}")
        for name in ("policy_mean_reg", "policy_std_reg"):  # L2 penalty weights: a negative one rewards growth
            check(getattr(self, name) >= 0, f"sac.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class DataConfig:
    meta_batch: int = 16
    """Tasks per gradient step."""
    batch_size: int = 256
    """RL transitions per task per gradient step."""
    context_size: int = 64
    """Context transitions per task (PEARL's embedding_batch_size)."""

    def __post_init__(self) -> None:
        for name in ("meta_batch", "batch_size", "context_size"):
            check(getattr(self, name) >= 1, f"data.{name} must be >= 1, got {getattr(self, name)}")

    def spec(self, num_context_draws: int = 1) -> DataSpec:
        return DataSpec(self.meta_batch, self.batch_size, self.context_size, num_context_draws)


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Convert a CLI string (or JSON value) to the field's declared type."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return _coerce(value, options[0], key)
    if origin is typing.Literal:
        check(value in typing.get_args(hint), f"{key} must be one of {typing.get_args(hint)}, got {value!r}")
        return value
    if origin is tuple:
        item = next((a for a in typing.get_args(hint) if a is not Ellipsis), int)
        parts = value
        if isinstance(value, str):
            parts = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
        try:
            return tuple(item(v) for v in parts)
        except (TypeError, ValueError):
            raise ValueError(f"{key} must be comma-separated {item.__name__} values, got {value!r}") from None
    if hint is bool:
        if isinstance(value, str):
            check(value.lower() in ("true", "false", "1", "0"), f"{key} must be true or false, got {value!r}")
            return value.lower() in ("true", "1")
        return bool(value)
    if hint in (int, float, str):
        try:
            out = hint(value)
        except ValueError:
            article = "an" if hint.__name__[0] in "aeiou" else "a"
            raise ValueError(f"{key} must be {article} {hint.__name__}, got {value!r}") from None
        # before the field's own range check, which would call nan "not >= 0"
        check(hint is not float or math.isfinite(out), f"{key} must be finite, got {out}")
        return out
    return value


def with_overrides(cfg: Any, overrides: dict[str, Any]) -> Any:
    """Apply dotted overrides ``{"sac.discount": 0.9}`` to nested frozen dataclasses; unknown keys raise."""
    for dotted, value in overrides.items():
        cfg = _replace_path(cfg, dotted.split("."), value, dotted)
    check_finite(cfg)
    return cfg


def check_finite(cfg: Any, prefix: str = "") -> None:
    """Every float of a nested config (tuples included) is finite: one generic check instead of one per
    field, since inf or nan in any coefficient only surfaces later as NaN metrics of a FINISHED run."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            check_finite(value, key + ".")
            continue
        for item in value if isinstance(value, tuple) else (value,):
            check(not isinstance(item, float) or math.isfinite(item), f"{key} must be finite, got {value!r}")


def _replace_path(cfg: Any, path: list[str], value: Any, dotted: str) -> Any:
    hints = typing.get_type_hints(type(cfg))
    names = [f.name for f in dataclasses.fields(cfg)]
    head = path[0]
    check(head in names, f"unknown config key {dotted!r} (valid here: {', '.join(names)})")
    current = getattr(cfg, head)
    if len(path) == 1:
        check(not dataclasses.is_dataclass(current), f"config key {dotted!r} is a group; set one of its fields")
        return dataclasses.replace(cfg, **{head: _coerce(value, hints[head], dotted)})
    check(dataclasses.is_dataclass(current), f"unknown config key {dotted!r}")
    return dataclasses.replace(cfg, **{head: _replace_path(current, path[1:], value, dotted)})


def flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dataclass -> ``{"a.b": value}`` (tuples kept), for MLflow params."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, key + "."))
        else:
            out[key] = value
    return out


def to_json(cfg: Any) -> str:
    """Canonical JSON (sorted keys): the basis of the config hash."""
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True, default=list)


def json_hash(text: str) -> str:
    """The config hash of a canonical JSON text (`to_json`): 16 hex digits of its SHA-256."""
    return hashlib.sha256(text.encode()).hexdigest()[:16]
