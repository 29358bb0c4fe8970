"""The one controller interface every back-end implements.

In the manner of safe-control-gym: model-based and learning controllers share ``reset``,
``act`` (``select_action``), ``learn``, ``save`` and ``load``.  The simulator times every
``act`` call itself, so compute-time statistics are measured the same way for every back-end.

Life cycle::

    controller = make_controller("lqr", problem)   # configure (studies/solvers registry)
    controller.reset(problem, rng)                  # once per run: build, allocate, draw
    u_s = controller.act(observation)               # every control step
    controller.summary()                            # per-run statistics for the metrics row
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .graph import Coupling


@dataclass(frozen=True, eq=False)
class Observation:
    """What a controller sees at a control time.

    Attributes
    ----------
    t : float
        Control time t_0 [s].
    step : int
        Index of the control call (0, 1, ...).
    x : array [M, 4]
        Error states (measured from the poses).
    x_n : array [M, n]
        Padded neighbourhood states x_{N_i}, own state first.
    params : array [M, 2K + 3]
        Error-model parameters at t (weights, reference speed and yaw rate).
    coupling : Coupling
        The task phase in force.
    beta : array [M]
        Attack probabilities (known to the defender, as in the paper).
    """

    t: float
    step: int
    x: np.ndarray
    x_n: np.ndarray
    params: np.ndarray
    coupling: Coupling
    beta: np.ndarray


class ActError(RuntimeError):
    """A controller's :meth:`Controller.act` raised during a simulation (the original exception
    is ``__cause__``; ``controller`` is its class name, ``step`` and ``t`` the control call)."""

    def __init__(self, controller: str, step: int, t: float, cause: BaseException):
        self.controller, self.step, self.t = controller, int(step), float(t)
        what = f"{type(cause).__name__}: {cause}".replace("\n", " ").strip()
        super().__init__(f"{controller}.act raised at control step {self.step} (t = {self.t:g} s): {what}")


class Controller:
    """Base class of all back-ends.

    Subclasses set ``name`` and implement :meth:`reset` and :meth:`act`; learners also
    :meth:`learn`, :meth:`save` and :meth:`load`.  Constructors take keyword options only and
    reject unknown ones (``TypeError``), like python-control.
    """

    name = "controller"
    #: Whether the controller improves itself online when ``learning`` is on.
    learns = False

    def __init__(self):
        self.learning = self.learns
        # Until a call succeeds, act and feedback go through guards that turn the AttributeError
        # of a controller whose state reset builds into one that says what to call; the first
        # call that succeeds removes its guard (instance attributes shadow the methods), so a
        # running controller pays nothing per call, and one that needs no reset works as before.
        self.act = self._guarded_act
        self.feedback = self._guarded_feedback

    def _guarded_act(self, obs):
        return self._guarded("act", obs)

    def _guarded_feedback(self, obs):
        return self._guarded("feedback", obs)

    def _guarded(self, method: str, obs):
        try:
            out = getattr(type(self), method)(self, obs)
        except AttributeError as exc:
            raise RuntimeError(f"{type(self).__name__}.{method}() failed ({type(exc).__name__}: {exc}): call "
                               f"reset(problem, rng) before {method}() (once per run; simulate() does it)") from exc
        guard = self.__dict__.get(method)
        if getattr(guard, "__func__", None) is getattr(Controller, f"_guarded_{method}"):
            del self.__dict__[method]
        return out

    def reset(self, problem, rng: np.random.Generator) -> None:
        """Prepare a run of ``problem``; random draws come from ``rng`` only."""
        raise NotImplementedError

    def act(self, obs: Observation) -> np.ndarray:
        """Defence input u_s [M, NU] for the observation (the simulator clips it to its box)."""
        raise NotImplementedError

    def feedback(self, obs: Observation) -> np.ndarray | None:
        """The defence u_s [M, NU] the current policy gives at ``obs``, without side effects.

        A state-feedback controller (a policy u_s = pi(x_{N_i}, params) that does not depend on
        the controller's history) returns what :meth:`act` would return with learning off,
        without learning, counting or warm-starting anything, so that an adversary can predict
        it at predicted states.  Controllers whose input is not such a law (MPC with warm
        starts, online learners while learning) return ``None``; an adversary then has to
        predict the defence some other way (for example by holding the last applied input).
        """
        return None

    def learn(self, enabled: bool = True) -> None:
        """Switch online learning on or off (no-op for controllers that do not learn)."""
        self.learning = bool(enabled) and self.learns

    def save(self, path) -> None:
        raise NotImplementedError(f"controller {self.name!r} has nothing to save")

    def load(self, path) -> None:
        raise NotImplementedError(f"controller {self.name!r} has nothing to load")

    def summary(self) -> dict[str, float]:
        """Per-run statistics merged into the metrics row (counts, residuals, gaps)."""
        return {}

    def manifest(self) -> dict:
        """Settings and decisions worth recording in a run's manifest."""
        return {}


#: id(controller) -> [thread ident, depth] of the runs in progress (:func:`claimed`).
_RUNS: dict[int, list] = {}
_RUNS_LOCK = threading.Lock()


@contextmanager
def claimed(controller):
    """Hold ``controller`` for one run (reset, then act every step) in the calling thread.

    A controller carries the state of the run it is in (its reset's arrays, warm starts, the
    learner's weights), so two threads stepping one object interleave two runs and both come
    out silently wrong.  The rule: one controller object is in at most one run at a time,
    runs nested in the same thread (a detector's calibration runs) included.  A run entered
    from a second thread while another holds the object raises ``RuntimeError``; give each
    thread its own controller (``make_controller`` again, or ``copy.deepcopy`` before the
    run).  Calls of ``act``/``reset`` outside :meth:`workbench.simulator.Simulator.run` are
    the caller's to keep to one thread."""
    key, me = id(controller), threading.get_ident()
    with _RUNS_LOCK:
        held = _RUNS.get(key)
        if held is not None and held[0] != me:
            raise RuntimeError(f"{type(controller).__name__} object is already in a run in another thread; one "
                               f"controller object runs in one thread at a time (its state is the run's): give "
                               f"each thread its own controller")
        if held is None:
            held = _RUNS[key] = [me, 0]
        held[1] += 1
    try:
        yield controller
    finally:
        with _RUNS_LOCK:
            held[1] -= 1
            if held[1] == 0:
                del _RUNS[key]


@runtime_checkable
class Learner(Protocol):
    """What studies need from a learning back-end (``isinstance(controller, Learner)``), beyond
    :class:`Controller`: its policy as data, its weights, and whether they are finite.

    Implemented by :class:`solvers.dslc.DSLCController` (dslc, drhrl, frozen); a plug-in
    learner implements the same methods to be trained by ``workbench train`` and swept with
    its policies recorded.
    """

    learns: bool

    def policy_data(self, **meta):
        """The current weights as a :class:`~workbench.policy.PolicyData` (``meta`` merged in)."""

    def initial_policy_data(self, **meta):
        """The weights the last ``reset`` started from."""

    def set_policy(self, data) -> None:
        """Start every later ``reset`` from the weights of ``data`` (a warm start)."""

    def weights(self) -> dict[str, np.ndarray]:
        """Copies of the current weights by name (e.g. ``critic``, ``actor``, ``attacker``)."""

    def weights_finite(self) -> bool:
        """Whether every weight is finite (a learner whose update diverged is not)."""

    def drift(self) -> dict[str, float]:
        """Relative weight drift since ``reset``, by ``drift_<name>``."""


#: The methods of :class:`Learner` (besides the ``learns`` attribute).
LEARNER_METHODS = tuple(k for k, v in vars(Learner).items() if not k.startswith("_") and callable(v))


def is_learner(candidate) -> bool:
    """Whether a controller, or a controller class, implements :class:`Learner`.

    An instance is checked with ``isinstance(candidate, Learner)``; a class (which a study
    checks before it builds anything) must declare ``learns`` and every method of
    :data:`LEARNER_METHODS` as a callable."""
    if not isinstance(candidate, type):
        return isinstance(candidate, Learner)
    return hasattr(candidate, "learns") and all(callable(getattr(candidate, k, None)) for k in LEARNER_METHODS)

