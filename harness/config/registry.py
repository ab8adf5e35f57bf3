"""Methods by name. Each listed module exposes ``METHOD: MethodSpec``; a new method adds one line."""

from __future__ import annotations

import importlib

from harness.catalog import unknown
from metacard.core.method import MethodSpec

METHOD_MODULES: dict[str, str] = {
    "pearl": "baselines.pearl",
    "rl2": "baselines.rl2",
    "varibad": "baselines.varibad",
    "metacard": "metacard.agent",
    "sfc": "baselines.sfc",
    "ccm": "baselines.ccm",
    "sac": "baselines.sac",
    "oracle": "baselines.oracle",
}


def method_names() -> tuple[str, ...]:
    return tuple(METHOD_MODULES)


def get_method(name: str) -> MethodSpec:
    if name not in METHOD_MODULES:
        raise ValueError(unknown("method", name, METHOD_MODULES))
    spec: MethodSpec = importlib.import_module(METHOD_MODULES[name]).METHOD
    return spec
