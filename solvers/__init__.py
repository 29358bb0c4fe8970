"""Controller back-ends.  Each lives in its own module and none imports another; studies
reach them only through :mod:`solvers.registry`."""

from .registry import available, make_controller, register

__all__ = ["available", "make_controller", "register"]
