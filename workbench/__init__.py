"""Ground floor of the DSLC workbench: the common problem definition and the machinery every
back-end and study shares (model, attacks, simulator, metrics).  Imports nothing above it."""

from .attacks import AttackSpec, draw_activation, make_attack
from .config import RunConfig
from .controller import Controller, Observation
from .detectors import DetectorSpec, detect, detection_metrics
from .errors import ConfigError
from .graph import Coupling, Graph
from .metrics import MetricSettings, Metrics, evaluate
from .model import ErrorModel, error_state
from .noise import NoiseSpec
from .problem import Costs, InitialCondition, Limits, Problem, Timing
from .reference import Reference
from .simulator import Simulator, calibrate, simulate
from .tasks import Task
from .trajectory import Trajectory

__version__ = "0.1.0"

__all__ = ["AttackSpec", "ConfigError", "Controller", "Costs", "Coupling", "DetectorSpec", "ErrorModel", "Graph",
           "InitialCondition", "Limits", "MetricSettings", "Metrics", "NoiseSpec", "Observation", "Problem", "Reference",
           "RunConfig", "Simulator", "Task", "Timing", "Trajectory", "calibrate", "detect", "detection_metrics",
           "draw_activation", "error_state", "evaluate", "make_attack", "simulate"]
