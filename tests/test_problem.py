"""Problem definition: presets, derived structure, and bad input through the API."""

import math

import numpy as np
import pytest

from workbench import AttackSpec, ConfigError, Costs, Graph, Limits, Problem, Reference, Task, Timing
from workbench import config


def test_paper_graphs_have_one_neighbour_each():
    for m in (2, 4, 6, 100):
        p = Problem(robots=m)
        c = p.coupling(0.0)
        assert c.slots == 1 and c.mask.all() and p.neighbourhood_dim == 8
        assert np.count_nonzero(c.leader_weight) == 2


def test_containment_keeps_slot_layout_when_the_leader_joins():
    p = Problem(task=Task(kind="containment"))
    (t0, before), (t1, after) = p.phases
    assert t1 == 10.0 and np.array_equal(before.neighbours, after.neighbours)
    assert before.weights[-1].tolist() == [1, 1, 1, 0] and after.weights[-1].tolist() == [1, 1, 1, 1]
    # The follower's target is the centroid of the active leaders.
    assert np.allclose(after.offsets[-1], after.offsets[:4].mean(axis=0))


def test_costs_presets_and_model_md_game_condition():
    paper, consistent = Costs(), Costs(preset="consistent")
    for beta, ok in ((0.1, True), (0.2, False), (0.5, False)):
        S = np.linalg.inv(paper.R_s) - beta * np.linalg.inv(paper.R_a)
        assert (np.linalg.eigvalsh(S).min() > 1e-12) == ok
    S = np.linalg.inv(consistent.R_s) - 1.0 * np.linalg.inv(consistent.R_a)
    assert np.linalg.eigvalsh(S).min() > 0


def test_initial_state_is_seeded_and_within_spread():
    p = Problem(robots=5)
    a, b = p.initial_state(np.random.default_rng(3)), p.initial_state(np.random.default_rng(3))
    assert np.array_equal(a, b)
    from workbench.model import desired_poses
    assert np.abs(a - desired_poses(p.reference.sample(0).q, p.coupling(0))).max() <= 0.5


BAD = [
    (dict(attack=dict(probability=1.5)), "attack.probability"),
    (dict(attack=dict(probability=-0.1)), "attack.probability"),
    (dict(robots=3, attack=dict(probability=[0.1, 0.2])), "attack.probability"),
    (dict(timing=dict(step=0.0)), "timing.step"),
    (dict(timing=dict(step=-1.0)), "timing.step"),
    (dict(timing=dict(horizon=0.07)), "timing.horizon"),
    (dict(timing=dict(control_interval=0.12)), "timing.control_interval"),
    (dict(graph=dict(preset="custom", adjacency=[[0, 0], [0, 0]], leader_access=[1, 0])), "graph"),
    (dict(task=dict(offsets=[[0, 0, 0], [1, 1, 1]])), "task.offsets"),
    (dict(costs=dict(defence_weight=[[1, 2], [0, 1]])), "costs.defence_weight"),
    (dict(costs=dict(attack_weight=[[1, 0], [0, -1]])), "costs.attack_weight"),
    (dict(costs=dict(state_weight=float("nan"))), "costs.state_weight"),
    (dict(timing=dict(duration=float("inf"))), "timing.duration"),
    (dict(task=dict(kind="swarm")), "task.kind"),
    (dict(attack=dict(model="jamming")), "attack.model"),
    (dict(reference=dict(kind="spiral")), "reference.kind"),
    (dict(colour="red"), "colour"),
    (dict(timing=dict(stepsize=0.1)), "timing.stepsize"),
    (dict(robots=0), "robots"),
    (dict(robots=2.5), "robots"),
    (dict(task=dict(kind="affine"), robots=3), "robots"),
    (dict(limits=dict(attack_bound=[1.0, -1.0])), "limits.attack_bound"),
    (dict(attack=dict(model="learned")), "attack.policy"),
    (dict(timing="fast"), "timing"),
    (dict(convention="implicit"), "convention"),
]


@pytest.mark.parametrize("data,field", BAD, ids=[f for _, f in BAD])
def test_bad_config_names_the_field(data, field):
    with pytest.raises(ConfigError) as info:
        config.from_dict(data)
    assert info.value.field == field
    assert "\n" not in str(info.value)


def test_api_rejects_unknown_keyword_arguments():
    with pytest.raises(TypeError):
        Problem(robot=2)
    with pytest.raises(TypeError):
        Timing(steps=3)
    with pytest.raises(ConfigError):
        from solvers import make_controller
        make_controller("lqr", gain=3)


def test_degenerate_sizes_are_refused_with_one_line():
    """A run shorter than one control step would simulate nothing and report IAE 0 (issue 16):
    refused, naming timing.duration; an initial spread beyond MAX_SPREAD would overflow the
    error map (RuntimeWarnings): refused, naming initial.spread."""
    import warnings

    from workbench.errors import ConfigError
    from workbench.problem import MAX_SPREAD, InitialCondition, Timing

    with pytest.raises(ConfigError, match=r"^timing\.duration: must be at least one control interval"):
        Timing(duration=1e-300)
    with pytest.raises(ConfigError, match=r"^timing\.duration"):
        Timing(duration=0.04, control_interval=0.05)
    assert Timing(duration=0.05).n_control == 1
    for spread in (1e308, (0.5, 1e308, 0.5, 0.5), MAX_SPREAD * 2):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with pytest.raises(ConfigError, match=r"^initial\.spread: must be in \[0, "):
                InitialCondition(spread=spread)
    assert InitialCondition(spread=MAX_SPREAD).half_widths(3).tolist() == [MAX_SPREAD] * 3


@pytest.mark.parametrize("key,value", [("adjacency", [[0, 1], [1, 0]]), ("leader_access", [5, 5])])
def test_a_custom_graph_key_on_a_preset_is_named_itself(key, value):
    with pytest.raises(ConfigError) as e:
        Graph(preset="paper", **{key: value})
    assert e.value.field == f"graph.{key}" and "custom" in str(e.value)


@pytest.mark.parametrize("text,field,hint", [("[attack]\nmodle = 'linear'\n", "attack.modle", "model"),
                                             ("[timing]\nduraton = 1.0\n", "timing.duraton", "duration"),
                                             ("[atack]\nmodel = 'linear'\n", "atack", "attack")])
def test_a_misspelt_key_gets_a_did_you_mean(tmp_path, text, field, hint):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        config.load(path)
    assert e.value.field == field and f"(did you mean {hint!r}?)" in str(e.value)


def test_a_byte_order_mark_is_not_an_error(tmp_path):
    path = tmp_path / "c.toml"
    path.write_bytes(b"\xef\xbb\xbfrobots = 3\n")
    assert config.load(path).problem.robots == 3
