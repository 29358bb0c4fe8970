"""Back-end settings as data: frozen dataclasses, validated once, turned into constructors.

A back-end declares one frozen settings dataclass (every field documented, every default
once, validation in ``__post_init__`` with :mod:`workbench.validation`, error fields named
without a prefix).  :func:`build` makes it from keyword options, rejecting unknown ones and
naming errors ``controller.NAME.FIELD``; :func:`keyword_signature` gives the controller's
``__init__`` the dataclass's fields as keyword-only parameters with the dataclass's defaults,
so ``inspect.signature`` (the registry's check of allowed options, ``--help`` texts) sees them
without the defaults being written twice.

Kernels: both compiled back-ends take ``kernel`` in :data:`KERNELS` and record
:func:`kernel_manifest`.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Iterable

from .errors import ConfigError, ConfigTypeError

#: The one kernel vocabulary of the compiled back-ends: ``auto`` (C when it builds, else the
#: reference, saying why), ``c`` (the same, warning if C is unavailable), ``reference`` (the
#: numpy / CasADi path the C is tested against).
KERNELS = ("auto", "c", "reference")
#: Earlier names of ``reference`` (DSLC: ``numpy``, DRMPC: ``casadi``), still accepted.
KERNEL_ALIASES = {"numpy": "reference", "casadi": "reference"}


def kernel_choice(value) -> str:
    """``value`` in :data:`KERNELS` (aliases mapped), else a one-line error naming ``kernel``."""
    from . import validation as V

    value = KERNEL_ALIASES.get(value, value) if isinstance(value, str) else value
    return V.choice("kernel", value, KERNELS)


def kernel_manifest(requested: str, used: str, note: str) -> dict:
    """The manifest record of a compiled back-end: ``{"requested", "used", "note"}``, ``used``
    being ``"c"`` or ``"reference"``."""
    return {"requested": requested, "used": used, "note": note}


def build(cls, options: dict, prefix: str, allowed: Iterable[str] | None = None, **fixed):
    """``cls(**fixed, **options)`` with unknown options rejected and errors named ``prefix + field``.

    ``allowed`` restricts the options to a subset of the fields (the others keep their
    defaults or the ``fixed`` values)."""
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    allowed = list(names if allowed is None else allowed)
    for key in options:
        if key not in allowed:
            raise ConfigError(f"{prefix}{key}", f"unknown option; allowed: {', '.join(allowed) or 'none'}")
    try:
        return cls(**fixed, **options)
    except ConfigTypeError as exc:
        raise ConfigTypeError(prefix + exc.field, exc.reason) from None
    except ConfigError as exc:
        raise ConfigError(prefix + exc.field, exc.reason) from None


def keyword_signature(cls, names: Iterable[str] | None = None) -> inspect.Signature:
    """``(self, *, field=default, ...)`` for the fields ``names`` (default: all) of dataclass ``cls``."""
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    params = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    for name in (fields if names is None else names):
        f = fields[name]
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else inspect.Parameter.empty)
        params.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=f.type))
    return inspect.Signature(params)


def boolean(field: str, value) -> bool:
    """A TOML/JSON boolean (not 0/1)."""
    if not isinstance(value, bool):
        raise ConfigTypeError(field, f"must be true or false, got {value!r}")
    return value
