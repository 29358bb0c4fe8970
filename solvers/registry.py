"""Registry of controller back-ends by name.

Back-ends are imported lazily, so that listing or validating names does not import CasADi
NLP builders or learners that the run will not use.
"""

from __future__ import annotations

import importlib

from workbench.errors import ConfigError

_REGISTRY: dict[str, tuple[str, str, dict]] = {
    "lqr": ("solvers.lqr", "LQRController", {}),
    "dslc": ("solvers.dslc", "DSLCController", {}),
    "drhrl": ("solvers.dslc", "DSLCController", {"attacker": False}),
    # the learner's initial policy, never updated (what learning adds is dslc/drhrl - frozen)
    "frozen": ("solvers.dslc", "FrozenController", {}),
    "drmpc": ("solvers.drmpc", "DRMPCController", {}),
}


def register(name: str, module: str, cls: str, **defaults) -> None:
    """Register ``module:cls`` under ``name`` with default keyword options."""
    _REGISTRY[name] = (module, cls, defaults)


def entry(name: str) -> tuple[str, str, dict]:
    """``(module, class name, default options)`` registered under ``name`` (to ship to workers)."""
    controller_class(name)  # validates the name
    module, cls, defaults = _REGISTRY[name]
    return module, cls, dict(defaults)


def available() -> tuple[str, ...]:
    """Registered names, in registration order."""
    return tuple(_REGISTRY)


def controller_class(name: str):
    if name not in _REGISTRY:
        raise ConfigError("controller", f"must be one of {', '.join(_REGISTRY)}; got {name!r}")
    module, cls, _ = _REGISTRY[name]
    return getattr(importlib.import_module(module), cls)


def make_controller(name: str, **options):
    """A new controller ``name`` configured with keyword ``options`` (unknown ones are rejected)."""
    import inspect

    cls = controller_class(name)
    merged = {**_REGISTRY[name][2], **options}
    allowed = [p.name for p in inspect.signature(cls.__init__).parameters.values() if p.kind is p.KEYWORD_ONLY]
    for key in merged:
        if key not in allowed:
            raise ConfigError(f"controller.{name}.{key}", f"unknown option; allowed: {', '.join(allowed) or 'none'}")
    return cls(**merged)
