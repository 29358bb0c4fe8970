r"""Checks of the ``ipopt_options`` and ``sqp_options`` tables against the solvers' own lists.

The tables are handed to CasADi when the local problems are built (:mod:`solvers.drmpc.local`):
``ipopt_options`` as IPOPT's own options (the ``ipopt`` dict of ``nlpsol(..., "ipopt", ...)``),
``sqp_options`` as CasADi options of ``nlpsol(..., "sqpmethod", ...)`` (the defence best
responses, and every NLP with ``solver="sqp"``; the project's epigraph SQP,
:mod:`solvers.drmpc.sqp`, takes ``max_iter`` and ``tol`` only).  CasADi and IPOPT refuse a bad
option only when a solver is built or run, with a multi-line traceback, and some bad values not
at all (``max_iter = 5.5`` is truncated; sqpmethod takes ``max_iter = -5``; its
``merit_memory = 0`` or ``lbfgs_memory = 0`` kill the process with SIGFPE).  These functions
check a table once, where the settings are built, and raise one
:class:`~workbench.errors.ConfigError` naming the option:

IPOPT
    Values must be numbers or strings (IPOPT has no booleans or tables).  The options are then
    given to IPOPT on a one-variable NLP, built and solved once (about 2 ms; IPOPT's own
    validation: names, types, ranges and settings, and a solve status ``Invalid_Option`` for
    e.g. an HSL linear solver that is not installed).  On a refusal the offending option is
    found by trying each alone, and the message takes its type and range from IPOPT's own
    documentation (``print_options_documentation``, parsed once per process, only when needed).
sqpmethod
    Names and types from CasADi's own option list of the plugin (``print_options()`` of a
    built solver); ranges, which CasADi does not declare, for its numeric options
    (:data:`SQP_RANGES`); then the same one-variable build and solve, whose RuntimeError (for
    example ``qpsol = "foo"`` or an unknown ``qpsol_options`` entry) becomes the one line.

Solver output during the checks is captured, not printed.
"""

from __future__ import annotations

import contextlib
import io
import math
import re
import threading
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca

from workbench import validation as V
from workbench.errors import ConfigError, ConfigTypeError
from workbench.settings import boolean

#: Meaningful ranges of sqpmethod's numeric options (CasADi declares types only): (low, high,
#: low open, high open).  ``merit_memory = 0`` and ``lbfgs_memory = 0`` divide by zero in CasADi.
SQP_RANGES = {
    "max_iter": (0, None, False, False), "min_iter": (0, None, False, False),
    "max_iter_ls": (0, None, False, False), "merit_memory": (1, None, False, False),
    "lbfgs_memory": (1, None, False, False), "max_iter_eig": (0, None, False, False),
    "tol_pr": (0, None, True, False), "tol_du": (0, None, True, False),
    "min_step_size": (0, None, False, False), "beta": (0, 1, True, True), "c1": (0, 1, True, True),
    "convexify_margin": (0, None, False, False), "gamma_0": (0, None, True, False),
    "gamma_max": (0, None, True, False), "gamma_1_min": (0, None, True, False),
}

#: IPOPT options the check does not hand to IPOPT: opening the file would write before the run.
_NOT_PROBED = ("output_file",)

_IPOPT_QUIET = {"print_level": 0, "sb": "yes"}
#: The quiet sqpmethod set-up of :mod:`solvers.drmpc.local` (the user's table goes on top).
_SQP_BASE = {"qpsol": "qrqp", "error_on_fail": False, "print_time": False, "print_header": False,
             "print_iteration": False, "print_status": False,
             "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}}

_LOCK = threading.Lock()
_ACCEPTED: dict = {}     # canonical repr of a checked table -> True (each table is tried once per process)


@contextlib.contextmanager
def _captured():
    """Capture what CasADi and IPOPT print (both go through Python's sys.stdout / sys.stderr)."""
    buf = io.StringIO()
    with _LOCK, contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        yield buf


def _tiny_nlp():
    """min (x - 1)^2 s.t. -1 <= x <= 2: one variable, one constraint."""
    x = ca.SX.sym("x")
    return {"x": x, "f": (x - 1) ** 2, "g": x}


@dataclass(frozen=True)
class _Refusal:
    error: str        # CasADi's RuntimeError text, or the solve status
    output: str       # what the solver printed meanwhile


def _reason(text: str) -> str:
    """The informative line of a CasADi error: file prefixes and "Error calling" frames dropped."""
    for line in text.splitlines():
        line = re.sub(r"^\S*\.(?:cpp|hpp):\d+:\s*", "", line.strip())
        line = re.sub(r'^Assertion ".*" failed:\s*', "", line)
        if line and not line.startswith("Error calling"):
            return line
    return text.strip().splitlines()[-1] if text.strip() else "refused"


def _key_text(key) -> str:
    return key if isinstance(key, str) else repr(key)


def _canonical(table: dict) -> str:
    return repr(sorted((_key_text(k), repr(v)) for k, v in table.items()))


# ---------------------------------------------------------------------------------- IPOPT
def _ipopt_try(options: dict) -> _Refusal | None:
    """None if IPOPT builds and solves the tiny NLP with ``options``; else the refusal."""
    probe = {k: v for k, v in options.items() if k not in _NOT_PROBED}
    with _captured() as out:
        try:
            solver = ca.nlpsol("drmpc_ipopt_options", "ipopt", _tiny_nlp(),
                               {"print_time": False, "error_on_fail": False, "ipopt": {**_IPOPT_QUIET, **probe}})
            solver(x0=0, lbg=-1, ubg=2)
        except RuntimeError as exc:
            return _Refusal(str(exc), out.getvalue())
    status = solver.stats().get("return_status")
    return _Refusal(str(status), out.getvalue()) if status == "Invalid_Option" else None


@dataclass(frozen=True)
class IpoptOption:
    """One option of IPOPT's documentation: kind ``"integer"``, ``"real"`` or ``"string"``, its
    valid range (as IPOPT writes it, None if unrestricted) and its possible string values."""

    name: str
    kind: str
    bounds: str | None
    values: tuple[str, ...]


@lru_cache(maxsize=1)
def ipopt_documentation() -> dict[str, IpoptOption]:
    """IPOPT's documented options (``print_options_documentation``, doxygen mode, advanced
    options included), parsed; empty if this IPOPT prints another format."""
    with _captured() as out:
        try:
            solver = ca.nlpsol("drmpc_ipopt_documentation", "ipopt", _tiny_nlp(),
                               {"print_time": False, "error_on_fail": False,
                                "ipopt": {"print_level": 5, "sb": "yes", "max_iter": 0,
                                          "print_options_documentation": "yes", "print_advanced_options": "yes",
                                          "print_options_mode": "doxygen"}})
            solver(x0=0, lbg=-1, ubg=2)
        except RuntimeError:
            return {}
    docs = {}
    for name, body in re.findall(r"\\anchor OPT_(\w+)\s*\n.*?<blockquote>(.*?)</blockquote>", out.getvalue(), re.S):
        kind = re.search(r"for this (integer|real|string) option", body)
        if kind is None:
            continue
        bounds = re.search(r"valid range for this \w+ option is (.*?) and its default", body, re.S)
        bounds = None if bounds is None or "unrestricted" in bounds.group(1) else \
            " ".join(bounds.group(1).replace("&le;", "<=").split())
        values = tuple(re.findall(r"^\s*- ([^:\s]+):", body, re.M))
        docs[name] = IpoptOption(name, kind.group(1), bounds, values)
    return docs


def _ipopt_range(doc: IpoptOption) -> str:
    """``"an integer >= 0"``, ``"a number in (0, 1)"``, ... from IPOPT's documented range."""
    what = {"integer": "an integer", "real": "a number", "string": "a string"}[doc.kind]
    if doc.bounds is None:
        return what
    name = re.escape(doc.name)
    m = re.fullmatch(rf"(?:(\S+) (<=|<) )?{name}(?: (<=|<) (\S+))?", doc.bounds)
    if m is None:
        return f"{what} with {doc.bounds}"
    lo, lop, hop, hi = m.groups()
    if lo is not None and hi is not None:
        return f"{what} in {'[' if lop == '<=' else '('}{lo}, {hi}{']' if hop == '<=' else ')'}"
    if lo is not None:
        return f"{what} {'>=' if lop == '<=' else '>'} {lo}"
    return f"{what} {hop} {hi}"


def _ipopt_refusal(field: str, key: str, value, refusal: _Refusal) -> ConfigError:
    """The one-line error for IPOPT refusing ``key = value`` alone."""
    docs = ipopt_documentation()
    doc = docs.get(key)
    err = refusal.error
    if "No such IPOPT option" in err:
        return ConfigError(field, f"unknown IPOPT option{V.did_you_mean(key, list(docs))}; allowed: the options of "
                                  "IPOPT's documentation (https://coin-or.github.io/Ipopt/OPTIONS.html)")
    if "type mismatch" in err or "is not a valid setting" in refusal.output:
        if doc is not None and doc.kind == "string" and doc.values:
            return ConfigError(field, f"must be one of {', '.join(doc.values)}; got {value!r}")
        if doc is not None:
            cls = ConfigTypeError if "type mismatch" in err else ConfigError
            return cls(field, f"must be {_ipopt_range(doc)}, got {value!r}")
        kind = re.search(r'is_(int|double|string)\(\)', err)
        what = {"int": "an integer", "double": "a number", "string": "a string"}[kind.group(1)] if kind else "valid"
        return ConfigError(field, f"must be {what} for IPOPT, got {value!r}")
    if err == "Invalid_Option":
        said = re.search(r"Exception message:\s*(.+)", refusal.output)
        said = said.group(1).strip() if said else _reason(refusal.output or err)
        return ConfigError(field, f"IPOPT refused {value!r} at a test solve (Invalid_Option): {said}")
    return ConfigError(field, f"IPOPT refused {value!r}: {_reason(err)}")


def check_ipopt_options(field: str, table: dict) -> dict:
    """``table`` (a copy) if IPOPT accepts it; else ConfigError naming ``field.key``.

    Parameters
    ----------
    field : str
        Name of the table in errors (``"ipopt_options"``).
    table : dict
        IPOPT option name -> number or string.
    """
    table = dict(table)
    for key, value in table.items():
        name = f"{field}.{_key_text(key)}"
        if not isinstance(key, str):
            raise ConfigTypeError(name, "IPOPT option names are strings")
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            shown = "a table" if isinstance(value, dict) else f"{type(value).__name__} {value!r}"
            raise ConfigTypeError(name, f"must be a number or a string (IPOPT has no tables or booleans; switches "
                                         f"take 'yes' / 'no'), got {shown}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(name, f"must be finite, got {value}")
        if isinstance(value, float) and not value.is_integer():
            doc = ipopt_documentation().get(key)
            if doc is not None and doc.kind == "integer":   # CasADi would truncate it
                raise ConfigTypeError(name, f"must be {_ipopt_range(doc)}, got {value!r}")
    canon = ("ipopt", _canonical(table))
    if table and canon not in _ACCEPTED:
        refusal = _ipopt_try(table)
        if refusal is not None:
            for key in sorted(table):              # name the option that IPOPT refuses alone
                alone = _ipopt_try({key: table[key]})
                if alone is not None and alone.error == "Invalid_Option" and key != "print_level":
                    alone = _ipopt_try({"print_level": 5, key: table[key]}) or alone   # IPOPT's reason
                if alone is not None:
                    raise _ipopt_refusal(f"{field}.{key}", key, table[key], alone)
            raise ConfigError(field, f"IPOPT refused the combination: {_reason(refusal.error)}")
        _ACCEPTED[canon] = True
    return table


# ---------------------------------------------------------------------------------- sqpmethod
@lru_cache(maxsize=1)
def sqpmethod_option_types() -> dict[str, str]:
    """CasADi's options of an ``nlpsol(..., "sqpmethod", ...)`` (plugin and generic): name -> type
    (``"OT_INT"``, ``"OT_DOUBLE"``, ...), from ``print_options()`` of a built solver."""
    with _captured() as out:
        solver = ca.nlpsol("drmpc_sqp_options", "sqpmethod", _tiny_nlp(), _SQP_BASE)
        solver.print_options()
    types = dict(re.findall(r'^> "(\w+)"\s+\[(OT_\w+)\]', out.getvalue(), re.M))
    for name in ca.nlpsol_options("sqpmethod"):     # the plugin's own, should the print format change
        types.setdefault(name, ca.nlpsol_option_type("sqpmethod", name))
    return types


def _number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float))


def _sqp_value(name: str, key: str, kind: str, value):
    """Type (CasADi's) and range (:data:`SQP_RANGES`) of one sqpmethod option."""
    if kind == "OT_BOOL":
        return boolean(name, value)
    if kind == "OT_INT":
        low, high, *_ = SQP_RANGES.get(key, (None, None, False, False))
        return V.integer(name, value, low=low, high=high)
    if kind == "OT_DOUBLE":
        low, high, low_open, high_open = SQP_RANGES.get(key, (None, None, False, False))
        return V.real(name, value, low=low, high=high, low_open=low_open, high_open=high_open)
    if kind == "OT_STRING":
        if not isinstance(value, str):
            raise ConfigTypeError(name, f"must be a string, got {value!r}")
        return value
    if kind == "OT_DICT":
        if not isinstance(value, dict):
            raise ConfigTypeError(name, f"must be a table, got {type(value).__name__} {value!r}")
        return value
    items = {"OT_INTVECTOR": lambda v: isinstance(v, int) and not isinstance(v, bool),
             "OT_DOUBLEVECTOR": _number, "OT_BOOLVECTOR": lambda v: isinstance(v, bool),
             "OT_STRINGVECTOR": lambda v: isinstance(v, str)}.get(kind)
    if items is None:
        raise ConfigTypeError(name, f"cannot be set from a configuration (CasADi type {kind})")
    if not isinstance(value, (list, tuple)) or not all(items(v) for v in value):
        raise ConfigTypeError(name, f"must be a list ({kind}), got {value!r}")
    return list(value)


def _sqp_try(options: dict) -> _Refusal | None:
    """None if sqpmethod builds and runs on the tiny NLP with ``options``; else the refusal."""
    opts = {**_SQP_BASE, **options}
    with _captured() as out:
        try:
            ca.nlpsol("drmpc_sqp_options", "sqpmethod", _tiny_nlp(), opts)(x0=0, lbg=-1, ubg=2)
        except RuntimeError as exc:
            return _Refusal(str(exc), out.getvalue())
    return None


def check_sqp_options(field: str, table: dict) -> dict:
    """``table`` (a copy, values normalised) if sqpmethod accepts it; else ConfigError naming
    ``field.key``.

    Parameters
    ----------
    field : str
        Name of the table in errors (``"sqp_options"``).
    table : dict
        CasADi sqpmethod option name -> value.
    """
    types = sqpmethod_option_types()
    out = {}
    for key, value in table.items():
        name = f"{field}.{_key_text(key)}"
        if key not in types:
            own = sorted(ca.nlpsol_options("sqpmethod"))
            raise ConfigError(name, f"unknown sqpmethod option{V.did_you_mean(key, sorted(types))}; allowed: "
                                    f"{', '.join(own)}, and CasADi's generic nlpsol options")
        out[key] = _sqp_value(name, key, types[key], value)
    canon = ("sqp", _canonical(out))
    if out and canon not in _ACCEPTED:
        refusal = _sqp_try(out)
        if refusal is not None:
            for key in sorted(out):
                alone = _sqp_try({key: out[key]})
                if alone is not None:
                    raise ConfigError(f"{field}.{key}", f"sqpmethod refused {out[key]!r}: {_reason(alone.error)}")
            raise ConfigError(field, f"sqpmethod refused the combination: {_reason(refusal.error)}")
        _ACCEPTED[canon] = True
    return out
