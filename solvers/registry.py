"""Registry of controller back-ends by name.

A controller name is one of

* a registered name (the built-ins below, or one added by :func:`register`);
* ``package.module:Class``: the class ``Class`` of an importable module (a plug-in that is
  not installed as a package: put its folder on ``PYTHONPATH``);
* the name of an entry point in the group :data:`ENTRY_POINT_GROUP` of an installed package,
  whose value is ``package.module:Class``::

      [project.entry-points."dslc_workbench.controllers"]
      my-mpc = "my_package.control:MyMPC"

A registered back-end may also declare the rows it contributes to ``workbench bench``
(:class:`BenchVariant`, :func:`bench_variants`), so that the benchmark lists no back-end by name.

Back-ends are imported lazily, so that listing or validating names does not import CasADi
NLP builders or learners that the run will not use.  :func:`entry` gives the
``(module, class, defaults)`` triple of any name, which a study ships to its worker processes
so that names registered at run time resolve there too (see ``docs/plugins.md``).
"""

from __future__ import annotations

import importlib
import inspect
import re
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from workbench.errors import ConfigError

#: Entry-point group through which installed packages register controller back-ends.
ENTRY_POINT_GROUP = "dslc_workbench.controllers"
#: ``package.module:Class``.
_QUALIFIED = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*$")



@dataclass(frozen=True)
class BenchVariant:
    """One row kind of ``workbench bench`` that a registered back-end declares.

    Attributes
    ----------
    label : str
        The row's ``backend`` name (unique over all back-ends, not ``simulator``).
    options : mapping
        Keyword options over the registered defaults (e.g. ``{"learn": False}``).
    iterations : bool
        The back-end takes bench's ``--iterations`` as its ``iterations`` option (h_m passes of
        a learner per control call), recorded in the row's note.
    capped : bool
        Runs only for M <= bench's ``--drmpc-max`` (an NLP per robot and step: costly at large
        M); larger teams get a ``skipped`` row with the reason.
    ratio_to : str or None
        Label of the row whose median at the same M divides this row's (the
        ``ratio_drmpc_dslc`` column).
    """

    label: str
    options: Mapping = field(default_factory=dict)
    iterations: bool = False
    capped: bool = False
    ratio_to: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))


_REGISTRY: dict[str, tuple[str, str, dict]] = {}
_BENCH: dict[str, tuple[BenchVariant, ...]] = {}


def register(name: str, module: str, cls: str, *, bench_variants=(), **defaults) -> None:
    """Register ``module:cls`` under ``name`` with default keyword options and the
    :class:`BenchVariant` rows it contributes to ``workbench bench`` (none by default)."""
    variants = tuple(bench_variants)
    taken = {v.label: other for other, vs in _BENCH.items() if other != name for v in vs}
    for v in variants:
        if not isinstance(v, BenchVariant):
            raise TypeError(f"bench_variants of {name!r}: expected BenchVariant, got {type(v).__name__}")
        if v.label in taken or v.label == "simulator":
            raise ValueError(f"bench label {v.label!r} of {name!r} is already used by {taken.get(v.label, 'bench')!r}")
    if len({v.label for v in variants}) != len(variants):
        raise ValueError(f"bench_variants of {name!r}: labels must be distinct")
    _REGISTRY[name] = (module, cls, defaults)
    _BENCH[name] = variants


def bench_variants() -> dict[str, tuple[str, BenchVariant]]:
    """``{label: (registered name, variant)}`` of every declared bench row, in registration order."""
    return {v.label: (name, v) for name, vs in _BENCH.items() if name in _REGISTRY for v in vs}


register("lqr", "solvers.lqr", "LQRController")
register("dslc", "solvers.dslc", "DSLCController", bench_variants=(
    BenchVariant("dslc", {"learn": True}, iterations=True),           # control step with online learning
    BenchVariant("dslc-deploy", {"learn": False}),                    # deployment: the actor only
    # the costate critic (the authors' form): compiled, and the numpy reference
    BenchVariant("dslc-costate", {"learn": True, "critic": "costate"}, iterations=True, ratio_to="dslc"),
    BenchVariant("dslc-costate-reference", {"learn": True, "critic": "costate", "kernel": "reference"},
                 iterations=True, ratio_to="dslc-costate"),
))
register("drhrl", "solvers.dslc", "DSLCController", attacker=False,
         bench_variants=(BenchVariant("drhrl", {"learn": True}, iterations=True),
                         BenchVariant("drhrl-costate", {"learn": True, "critic": "costate"}, iterations=True,
                                      ratio_to="drhrl")))
# the learner's initial policy, never updated (what learning adds is dslc/drhrl - frozen)
register("frozen", "solvers.dslc", "FrozenController")
register("drmpc", "solvers.drmpc", "DRMPCController",
         bench_variants=(BenchVariant("drmpc", capped=True, ratio_to="dslc"),))


def entry_points() -> dict[str, str]:
    """``{name: "module:Class"}`` of the installed packages' :data:`ENTRY_POINT_GROUP` entries."""
    from importlib.metadata import entry_points as installed

    return {ep.name: ep.value for ep in installed(group=ENTRY_POINT_GROUP)}


def _lookup(name: str, field: str) -> tuple[str, str, dict]:
    if not isinstance(name, str):
        raise ConfigError(field, f"must be a controller name, got {type(name).__name__} {name!r}")
    if name in _REGISTRY:
        return _REGISTRY[name]
    if ":" in name:
        if not _QUALIFIED.match(name):
            raise ConfigError(field, f"a plug-in controller is package.module:Class, got {name!r}")
        module, cls = name.split(":")
        return module, cls, {}
    plugins = entry_points()  # scanned once per lookup
    if name in plugins and _QUALIFIED.match(plugins[name]):
        module, cls = plugins[name].split(":")
        register(name, module, cls)  # resolved once; shipped to workers by entry()
        return _REGISTRY[name]
    from workbench.validation import choice_error

    raise choice_error(field, name, _names(plugins) + ("package.module:Class",))


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".replace("\n", " ").strip()


def _resolve(name: str, field: str):
    """``(module, class name, defaults, class)`` of ``name``: one lookup, one import."""
    module, cls, defaults = _lookup(name, field)
    builtin = module.startswith("solvers.")
    try:
        imported = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if builtin and exc.name != module:  # a built-in's optional dependency: the caller names it
            raise
        raise ConfigError(field, f"cannot import {module} for controller {name!r} ({exc}); is it installed "
                                 "or on PYTHONPATH?") from None
    except Exception as exc:  # a plug-in's SyntaxError or whatever its import raises
        if builtin:
            raise
        raise ConfigError(field, f"cannot import {module} for controller {name!r}: {_one_line(exc)}") from None
    obj = getattr(imported, cls, None)
    if obj is None:
        raise ConfigError(field, f"module {module} has no class {cls!r} (controller {name!r})")
    if not (inspect.isclass(obj) and callable(getattr(obj, "reset", None)) and callable(getattr(obj, "act", None))):
        raise ConfigError(field, f"{module}:{cls} is not a controller class (it needs reset(problem, rng) and act(obs))")
    from workbench.controller import Controller

    unimplemented = [m for m in ("reset", "act") if getattr(obj, m) is getattr(Controller, m)]
    if unimplemented:
        raise ConfigError(field, f"{module}:{cls} does not implement {' and '.join(unimplemented)} (the base class's "
                                 "raise NotImplementedError); name a subclass that does")
    try:
        required = [p.name for p in inspect.signature(obj).parameters.values()
                    if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty]
    except (TypeError, ValueError):  # no signature to read: construction will tell
        required = []
    if required:
        raise ConfigError(field, f"{module}:{cls} cannot be a controller: its constructor needs positional "
                                 f"argument(s) {', '.join(required)}; controllers take keyword options only")
    return module, cls, defaults, obj


def is_builtin(name: str) -> bool:
    """Whether ``name`` resolves to one of this package's back-ends (``solvers.*``): their
    failures are bugs to trace, a plug-in's are reported in one line naming it."""
    try:
        return _lookup(name, "controller")[0].startswith("solvers.")
    except ConfigError:
        return False


def entry(name: str) -> tuple[str, str, dict]:
    """``(module, class name, default options)`` of ``name`` (to ship to workers); validates the
    name and that the class imports."""
    module, cls, defaults, _ = _resolve(name, "controller")
    return module, cls, dict(defaults)


def _names(plugins: dict) -> tuple[str, ...]:
    return tuple(_REGISTRY) + tuple(sorted(set(plugins) - set(_REGISTRY)))


def available() -> tuple[str, ...]:
    """Registered names, in registration order, then installed plug-ins not yet resolved."""
    return _names(entry_points())


def controller_class(name: str, field: str = "controller"):
    """The class registered under ``name`` (ConfigError naming ``field`` if there is none).

    A missing optional dependency of a built-in back-end propagates as ModuleNotFoundError; a
    plug-in that cannot be imported (whatever its import raises), that is not a controller
    class, or whose constructor needs positional arguments, is a ConfigError."""
    return _resolve(name, field)[3]


def option_names(cls) -> list[str]:
    """The keyword options of a controller class (its constructor's keyword-only parameters)."""
    return [p.name for p in inspect.signature(cls.__init__).parameters.values() if p.kind is p.KEYWORD_ONLY]


def check_options(name: str, options: dict, field: str = "controller"):
    """The class of ``name`` after checking that every key of ``options`` (over the registered
    defaults) is one of its keyword options: a ConfigError naming ``controller.<name>.<key>``
    otherwise (the name itself is checked as by :func:`controller_class`, naming ``field``).
    Values are the constructor's to check."""
    _, _, defaults, cls = _resolve(name, field)
    allowed = option_names(cls)
    for key in {**defaults, **options}:
        if key not in allowed:
            raise ConfigError(f"controller.{name}.{key}", f"unknown option; allowed: {', '.join(allowed) or 'none'}")
    return cls


def make_controller(name: str, **options):
    """A new controller ``name`` configured with keyword ``options`` (unknown ones are rejected;
    a TypeError from the constructor is a ConfigError naming ``controller.<name>``)."""
    module, _, defaults, cls = _resolve(name, "controller")
    merged = {**defaults, **options}
    check_options(name, options)
    try:
        return cls(**merged)
    except ConfigError:  # the constructor's own named refusal (ConfigTypeError is a TypeError too)
        raise
    except TypeError as exc:  # a required keyword option not given, or a plug-in's own signature
        raise ConfigError(f"controller.{name}", f"cannot be constructed with options {sorted(merged)}: "
                                                f"{_one_line(exc)}") from None
    except Exception as exc:  # a plug-in's constructor failing is the plug-in's bug, named in one line
        if module.startswith("solvers."):
            raise
        raise ConfigError(f"controller.{name}", f"constructor raised {_one_line(exc)}") from None
