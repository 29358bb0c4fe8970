"""The catalogue of named studies (``workbench study NAME``): one module per study.

Every module of this package that defines ``STUDY`` (a :class:`~studies.catalogue.base.Study`)
is a study; the module is named after the study, with underscores (``table-performance`` ->
``table_performance.py``).  :data:`STUDIES` holds them in the order of :attr:`Study.order`.
Adding a study is adding one module (and its test): its sweeps, its table and figure writers,
its help line, its findings and, where the paper has a table for it, the paper's values beside
it (``<table>.csv`` and the module's ``<module>.toml``, read by :mod:`studies.catalogue.paper`).
"""

from __future__ import annotations

import importlib
import pkgutil

from workbench.errors import ConfigError

from .base import Finding, Study, StudyResult, read_result

__all__ = ["STUDIES", "Finding", "Study", "StudyResult", "discover", "get", "read_result"]


def discover(path, package: str) -> dict[str, Study]:
    """Every ``STUDY`` of the modules of ``package`` (its ``__path__`` is ``path``), by name, in
    :attr:`Study.order`; a ``STUDY`` that is not the Study named after its module, or two
    studies of one order, is a programming error (raised at import)."""
    found = []
    for info in pkgutil.iter_modules(path):
        module = importlib.import_module(f"{package}.{info.name}")
        study = getattr(module, "STUDY", None)
        if study is None:
            continue
        if not isinstance(study, Study) or study.name.replace("-", "_") != info.name:
            raise TypeError(f"{module.__name__}.STUDY must be the Study named {info.name.replace('_', '-')!r}")
        found.append(study)
    orders = [s.order for s in found]
    if len(set(orders)) != len(orders):
        raise ValueError(f"two studies share an order: {sorted(orders)}")
    return {s.name: s for s in sorted(found, key=lambda s: s.order)}


#: Every study of the catalogue, by name, in the order of the index and the report.
STUDIES: dict[str, Study] = discover(__path__, __name__)


def get(name: str) -> Study:
    """The study ``name`` (ConfigError naming ``study`` for an unknown name)."""
    if name not in STUDIES:
        raise ConfigError("study", f"must be one of {', '.join(STUDIES)}; got {name!r}")
    return STUDIES[name]
