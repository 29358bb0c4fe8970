"""Top floor: command-line studies.  Reaches back-ends only through :mod:`solvers.registry`."""
