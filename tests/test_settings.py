"""Back-end settings as data: one frozen dataclass per back-end, its defaults in one place, one
kernel vocabulary and one manifest form, and the Learner protocol studies use."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from solvers import make_controller
from solvers.drmpc.controller import DRMPCController, DRMPCSettings
from solvers.dslc import FROZEN_OPTIONS, DSLCController, DSLCSettings, FrozenController
from workbench import Problem
from workbench.controller import Learner
from workbench.errors import ConfigError
from workbench.settings import KERNELS


@pytest.mark.parametrize("cls, settings, names", [(DSLCController, DSLCSettings, None),
                                                  (FrozenController, DSLCSettings, FROZEN_OPTIONS),
                                                  (DRMPCController, DRMPCSettings, None)])
def test_constructor_options_are_the_settings_fields_with_their_defaults(cls, settings, names):
    """The keyword-only parameters the registry checks are the dataclass's fields (a subset for
    frozen), with the dataclass's defaults: the defaults exist once."""
    params = [p for p in inspect.signature(cls.__init__).parameters.values() if p.kind is p.KEYWORD_ONLY]
    fields = {f.name: f.default for f in dataclasses.fields(settings)}
    assert [p.name for p in params] == list(names or fields)
    assert all(p.default == fields[p.name] for p in params)
    assert dataclasses.is_dataclass(settings) and settings.__dataclass_params__.frozen


def test_settings_validated_once_with_prefixed_one_line_errors():
    c = make_controller("drhrl", eta_c=0.5)
    assert isinstance(c.settings, DSLCSettings) and c.settings.eta_c == 0.5 and c.settings.attacker is False
    with pytest.raises(ConfigError, match=r"^controller\.drhrl\.iterations: must be an integer in \[1, 1000\]"):
        make_controller("drhrl", iterations=0)
    with pytest.raises(ConfigError, match=r"^controller\.frozen\.learn: unknown option"):
        make_controller("frozen", learn=True)
    assert make_controller("frozen").settings.learn is False
    with pytest.raises(ConfigError, match=r"^controller\.drmpc\.gap_tol: must be in \(0\.0, inf\]"):
        make_controller("drmpc", gap_tol=0.0)
    assert make_controller("drmpc").settings.scenarios == 6 and make_controller("drmpc", method="exchange").settings.scenarios == 4
    with pytest.raises(ConfigError, match=r"^controller\.dslc\.kernel: must be one of auto, c, reference"):
        make_controller("dslc", kernel="numba")


@pytest.mark.parametrize("name, alias", [("dslc", "numpy"), ("drmpc", "casadi")])
def test_one_kernel_vocabulary_and_manifest_form(name, alias):
    """Both compiled back-ends take auto / c / reference (their old names for the reference are
    accepted) and record {requested, used, note} with used in {c, reference}."""
    p = Problem(robots=2)
    for kernel in (*KERNELS, alias):
        c = make_controller(name, kernel=kernel)
        c.reset(p, np.random.default_rng(0))
        record = c.manifest()["kernel"]
        assert set(record) == {"requested", "used", "note"}
        assert record["requested"] == ("reference" if kernel == alias else kernel)
        assert record["used"] in ("c", "reference")
        if record["requested"] == "reference":
            assert record["used"] == "reference"


def test_learner_protocol():
    """dslc, drhrl and frozen are Learners (policy data, weights, finiteness); lqr and drmpc are not."""
    assert all(isinstance(make_controller(n), Learner) for n in ("dslc", "drhrl", "frozen"))
    assert not any(isinstance(make_controller(n), Learner) for n in ("lqr", "drmpc"))
    c = make_controller("dslc", kernel="reference")
    c.reset(Problem(robots=2), np.random.default_rng(0))
    w = c.weights()
    assert set(w) == {"critic", "actor", "attacker"} and c.weights_finite()
    w["critic"][:] = np.nan          # copies: the controller is not touched
    assert c.weights_finite()
    c.Wc[0, 0] = np.inf
    assert not c.weights_finite()
