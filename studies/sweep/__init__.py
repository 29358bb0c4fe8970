r"""Attack sweeps: every controller on a grid of team sizes, attack probabilities, attack
bounds, seeds and attack models, with common random numbers, durable cells and a local or Dask
executor.

Cells and common random numbers
-------------------------------
A *cell* is (controller, M, beta, seed, attack) and, in a sweep with an attack-bound axis, the
attack bound.  The cells that differ only in the controller form a *group*; every controller
of a group gets

* the same initial poses ``problem.initial_state(rng)``,
* the same Bernoulli activation sequence ``draw_activation(rng, beta, n)`` [n, M],
* the same attack policy, and the same child seeds for the attack's and the controller's own
  random draws,

because the group's generator is ``default_rng(SeedSequence(base_seed, spawn_key=h))`` with
``h`` the first 128 bits of ``sha256("attack|M|beta|seed")``: derived from the cell's values,
never from its position in the grid or from which worker runs it.  Adding a beta value to a
sweep therefore leaves the other cells' numbers unchanged.

The attack bound
----------------
``attack_bounds`` (``--attack-bound``) adds the axis ``limits.attack_bound``: each value is a
bound on both channels (or a pair), the defence box stays the configuration's.  The bound is
*not* part of the hashed key: cells that differ only in the bound get the same initial poses,
activations and child seeds, like the controllers of a group, so that a curve against the
bound is a paired comparison; and a sweep without the axis (``attack_bounds = None``: the
configuration's bound) keeps exactly the numbers, cell keys and trained policies it had before
the axis existed.  With the axis, cell keys and training keys carry ``_a<bound>``, and each
training run below is made per bound (with the same generator for every bound, the bound
again being the only difference).

The best-response attack
------------------------
``attack = "best-response"`` gives every controller its own attacker: one
:func:`workbench.adversary.train_best_response` run per (controller label, M, beta, bound),
against that controller built from the cell's back-end and options, for
``response_episodes`` episodes with ``response_validation`` validation episodes per candidate
and the :class:`~workbench.adversary.BestResponseSettings` fields of ``response_options``.  It
is seeded from the base seed and the training key alone (``sha256("best-response|" + key)``),
never from a cell's seed, so all seeds of that (controller, M, beta) face the same frozen
attacker.  The attacker is saved as ``OUT/policies/best-response_<label>_M<M>_b<beta>.npz``
(with ``.json``: training curve, validation scores and the kept candidate; ``.curve.csv``),
reused on ``--resume``, and replayed in the cells like the learned attacker.

The learned attack
------------------
``attack = "learned"`` replays the attacker network of a DSLC training run (the ``trainer``
back-end, default ``dslc``, through the registry and its ``policy_data()``).  One training
run is made per (training team size, training beta) -- by default the cell's own M and beta --
with a generator derived from the base seed alone (not from the cell's seed), so all seeds and
all controllers of that (M, beta) face the same frozen attacker.  The plant is not attacked
during training (``train_attack = "none"``): the attacker is the learner's own maximising
player.  Policies are saved to ``OUT/policies/<key>.npz`` and reused on ``--resume``.  A
controller option whose value is the string ``"@trained"`` is replaced by that policy's path
(deploying a trained defence, e.g. ``{"policy": "@trained", "learn": False}``), and
``"@initial"`` by the path of the weights that training run started from
(``OUT/policies/<key>.initial.npz``: the ``frozen`` row of a deployment study, so that the
table shows what the training added).  With ``attack_policy`` set, that file is the attacker
of every cell and nothing is trained.

Execution
---------
``workers = 1`` runs the jobs in this process, ``workers > 1`` in a ``concurrent.futures``
process pool (``spawn``; one BLAS thread per worker), ``scheduler = "tcp://HOST:PORT"`` on a
``dask.distributed`` cluster (:mod:`.executors`, ``docs/cluster.md``).  A job is plain data:
its configuration, its back-end's registry entry (so plug-ins resolve in any worker,
``docs/plugins.md``) and the bytes of the policy files it reads; results come back as data and
only this process writes to ``OUT``.  The executor never changes a number: runs.csv is
identical with 1 worker, N workers and Dask, except for the two compute-time columns
(:data:`TIMING_COLUMNS`), which are measured wall time.

Durability
----------
This process writes every finished cell atomically to ``OUT/cells/<key>.json`` as soon as it
arrives, after validating it; ``runs.csv`` and the tables are rebuilt from the cell files at
the end.  ``resume=True`` runs only the cells without a valid cell file, so an interrupted
sweep (Ctrl-C, kill) rerun with ``--resume`` ends with the same runs.csv as an uninterrupted
one.  A cell that raises is recorded with ``status = "error"`` and the exception in
``message``, and the sweep goes on; the ``sweep`` command exits 1 when every cell failed.  The
folder rules (a new or empty folder, or the same sweep's with ``--resume``; damaged cells run
again; runs.csv only from validated cells) are in :mod:`.store`.

Layout
------
========================  =================================================================
:mod:`.spec`              :class:`SweepSpec`: axes, options, bounds (:data:`MAX_CELLS`), labels
:mod:`.cells`             :class:`Cell`, :func:`plan`, hashed keys and seeds, cell configurations
:mod:`.checks`            :func:`validate`: everything checkable before the folder is made
:mod:`.jobs`              work units as data (cells through :func:`studies.runner.run`)
:mod:`.executors`         in-process, ``concurrent.futures`` pool, Dask
:mod:`.store`             the folder: rules, validated cell records, runs.csv and tables
:mod:`.driver`            :func:`run_sweep`: check, train, run cells, write outputs
:mod:`.command`           the ``workbench sweep`` command
========================  =================================================================
"""

from ..flags import parse_values
from .cells import (Cell, attack_bound_of, cell_config, cell_seed, group_draws, group_seed, initial_path, plan,
                    response_config, response_seed, train_config)
from .cells import merge
from .checks import check_policy, response_settings, validate
from .command import learner_options, spec_from_flags, sweep
from .driver import SweepResult, resolve, run_sweep
from .executors import SCHEDULER_TIMEOUT, WORKER_ENV, connect
from .jobs import CURVE_MAX_POSES, CURVE_MAX_ROBOTS, execute
from .spec import (ATTACKS, INITIAL, LATER_FIELDS, MAX_CELLS, PLACEHOLDERS, REPLAYED, RESPONSE, TRAIN_ATTACKS,
                   TRAINED, SweepSpec, beta_label, bound_label, check_bounds, iae_start)
from .store import RUN_COLUMNS, SUMMARY_COLUMNS, TIMING_COLUMNS, response_record, strict_json, write_outputs


__all__ = ["ATTACKS", "CURVE_MAX_POSES", "CURVE_MAX_ROBOTS", "Cell", "INITIAL", "LATER_FIELDS", "MAX_CELLS",
           "PLACEHOLDERS", "REPLAYED", "RESPONSE", "RUN_COLUMNS", "SCHEDULER_TIMEOUT", "SUMMARY_COLUMNS",
           "SweepResult", "SweepSpec", "TIMING_COLUMNS", "TRAINED", "TRAIN_ATTACKS", "WORKER_ENV", "attack_bound_of",
           "beta_label", "bound_label", "cell_config", "check_bounds", "check_policy", "connect", "execute",
           "cell_seed", "group_draws", "group_seed", "iae_start", "initial_path", "learner_options", "merge", "parse_values", "plan",
           "resolve", "response_config", "response_record", "response_seed", "response_settings", "run_sweep",
           "spec_from_flags", "strict_json", "sweep", "train_config", "validate", "write_outputs"]
