"""configs/tune_robot_arm.yaml tunes the default arm study's controller (configs/robot_arm.yaml's
``npgmv_constrained``) on that study's scenario: the two files cannot drift apart silently.

Checks (no tune is run): the tune config validates; its tuned controller's config equals the
study's constrained NPGMV field by field (horizon, profile, limits, QP settings, weights); its
scenario keeps the study's reference kind and move time, disturbance, noise, actuator rate limits,
io delay and divergence bounds (only the time line is compressed), its plant and uncertainty are
the study's; the problem builds (with the candidate and sample counts cut to one) and the built
controller has the horizon, move profile and rate limits of the study's built controller; the
start (the config's PD-derived weights) passes the §6.2 screen; the rate-limit screen is refused
for this controller (its QP keeps the moves within the limit).
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import yaml

from experiments.build import build_study
from experiments.config import load_config, validate_config
from experiments.tune_problem import build_problem

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TUNE = CONFIGS / "tune_robot_arm.yaml"
STUDY = CONFIGS / "robot_arm.yaml"
STUDY_KEY = "npgmv_constrained"


def _configs():
    return load_config(TUNE, kind="tune"), load_config(STUDY, kind="run")


def test_tuned_controller_is_the_studys_constrained_npgmv():
    tune, study = _configs()
    assert tune.tune == STUDY_KEY
    assert tune.controllers[tune.tune].model_dump() == study.controllers[STUDY_KEY].model_dump()
    assert tune.controllers["pd"].model_dump() == study.controllers["pd"].model_dump()
    lim = tune.controllers[tune.tune].limits
    assert lim.active and list(lim.du_max) == [3.0, 3.0]  # the limits bind in the QP


def test_scenario_and_plant_are_the_studys():
    tune, study = _configs()
    a, b = tune.scenario, study.scenario
    for field in ("Ts", "substeps", "initial_output", "disturbance", "measurement_noise"):
        assert getattr(a, field) == getattr(b, field), field
    assert a.io_delay == b.io_delay and a.divergence == b.divergence
    assert a.reference.kind == b.reference.kind == "point_to_point"
    assert a.reference.move_time == b.reference.move_time
    # the same targets in the same order; only the start times are compressed
    targets = [[p[1] for p in joint] for joint in a.reference.points]
    assert targets == [[p[1] for p in joint] for joint in b.reference.points]
    assert a.duration < b.duration
    assert a.actuator.rate_limit == b.actuator.rate_limit
    assert a.actuator.inform_controller == b.actuator.inform_controller
    assert STUDY_KEY in a.actuator.apply_to and STUDY_KEY in b.actuator.apply_to
    assert tune.plant.model_dump() == study.plant.model_dump()
    # the validation uncertainty is wider than the training one, never narrower
    assert set(tune.validation.uncertainty) >= set(tune.plant.uncertainty)
    cands = tune.search.candidates
    assert cands.family == "pid" and cands.screen == "delay_free"
    assert not cands.rate_limit_screen  # refused for this controller (the test below)


def test_problem_builds_with_the_studys_controller():
    data = yaml.safe_load(TUNE.read_text())
    data["search"]["candidates"]["n"] = 1
    data["search"].update(n_train=1, n_heldout=1)
    data["validation"]["n"] = 1
    problem = build_problem(validate_config(data, "tune"))
    study = build_study(load_config(STUDY, kind="run"), keys=[STUDY_KEY])
    ref = study.controllers[STUDY_KEY].ctrl
    ctrl = problem.ctrl
    assert problem.key == STUDY_KEY and ctrl.horizon == ref.horizon == 40
    assert ctrl.profile == ref.profile and ctrl.beta == ref.beta == 1
    assert ctrl.delay == ref.delay
    assert ctrl.constraints is not None
    for name in ("du_min", "du_max", "u_min", "u_max"):
        got, want = np.asarray(getattr(ctrl.constraints, name)), getattr(ref.constraints, name)
        np.testing.assert_array_equal(got, np.asarray(want), err_msg=name)
    np.testing.assert_allclose(np.asarray(ctrl.constraints.du_max), [3.0, 3.0])
    # the start's weights are the study's (same PID-derived F0 at the same operating point)
    np.testing.assert_allclose(
        np.asarray(problem.base_params.Fc.F0),
        np.asarray(study.controllers[STUDY_KEY].params.Fc.F0),
        rtol=1e-12,
    )
    assert problem.family.name == "pid" and problem.family.start_record["reason"] == ""
    assert problem.rankable[0]


def test_rate_limit_screen_is_refused_when_the_qp_keeps_the_rate():
    """The tuned controller's QP keeps every move within the actuator's rate limit, so the limiter
    never acts: its describing-function test is refused (one error naming the field), and is
    accepted again once the actuator's limit is tighter than the QP's."""
    import pytest

    from experiments.config import ConfigError

    data = yaml.safe_load(TUNE.read_text())
    data["search"]["candidates"]["rate_limit_screen"] = True
    with pytest.raises(ConfigError, match=r"search\.candidates\.rate_limit_screen: .*never acts"):
        validate_config(data, "tune")
    data["scenario"]["actuator"]["rate_limit"] = [2.0, 2.0]  # now the limiter clips the QP's moves
    assert validate_config(data, "tune").search.candidates.rate_limit_screen


def test_gradient_rollouts_solve_the_qp_tighter():
    """The refinement's forward-mode rollouts run the constrained controller's QP to
    GRADIENT_QP_TOL (its derivative is the KKT system's at the active set found; qp.tol 1e-8
    measured 1-54 % off central differences on this loop, 1e-12 within 1.3e-3); the values and
    the guard keep the configured tolerance and every other option."""
    from experiments.tune_refine import GRADIENT_QP_TOL, _forward_loop, _tightened

    data = yaml.safe_load(TUNE.read_text())
    data["search"]["candidates"]["n"] = 1
    data["search"].update(n_train=1, n_heldout=1)
    data["validation"]["n"] = 1
    problem = build_problem(validate_config(data, "tune"))
    fwd = _forward_loop(problem)
    base, tight = problem.loop.controller.spec, fwd.controller.spec
    assert base.qp_options["tol"] == 1e-8 and tight.qp_options["tol"] == GRADIENT_QP_TOL
    assert tight.qp_options["iters"] == base.qp_options["iters"] == 30
    assert (tight.N, tight.profile, tight.qp_compact) == (base.N, base.profile, base.qp_compact)
    assert not fwd.safe_gradients and _forward_loop(problem).controller is fwd.controller
    assert _tightened(problem)  # so the refinement's log calls its loss the gradient loss
    with jax.enable_x64(False):  # float32 raises both tolerances to the same floor
        assert not _tightened(problem)
    loose = data["controllers"][data["tune"]]["qp"]
    loose["tol"] = GRADIENT_QP_TOL
    same = build_problem(validate_config(data, "tune"))
    assert not _tightened(same) and _forward_loop(same).controller is same.loop.controller
