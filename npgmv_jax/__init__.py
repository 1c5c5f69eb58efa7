"""npgmv-jax: Nonlinear Predictive Generalized Minimum Variance control in JAX.

Public API (see README): model pieces, control profiles, controller factories.
"""

from .control import (
    Controller,
    Diagnostics,
    NPGMVParams,
    NPGMVState,
    make_gpc,
    make_npgmv,
    preview_window,
)
from .estimator import EstimatorState
from .model import (
    AugMatrices,
    ControlWeighting,
    Disturbance,
    ErrorWeighting,
    InputSubsystem,
    SDMatrices,
    StateDependentModel,
    augment,
    control_weighting_static,
    control_weighting_tf,
    error_weighting_static,
    error_weighting_tf,
    identity_input,
    no_disturbance,
    pid_tf,
    tf_to_ss,
)
from .predictor import Prediction, Signals, predict_horizon, predict_k_steps
from .profiles import connection_matrix, first_sample_selector, validate_profile
from .stability import (
    diverged_fraction,
    linearise_closed_loop,
    linearise_loop,
    small_gain_margin,
    spectral_radius,
)
from .transforms import expose_through_term, relative_degree

__version__ = "0.1.0"

__all__ = [
    "AugMatrices",
    "ControlWeighting",
    "Controller",
    "Diagnostics",
    "Disturbance",
    "ErrorWeighting",
    "EstimatorState",
    "InputSubsystem",
    "NPGMVParams",
    "NPGMVState",
    "Prediction",
    "SDMatrices",
    "Signals",
    "StateDependentModel",
    "augment",
    "connection_matrix",
    "control_weighting_static",
    "control_weighting_tf",
    "error_weighting_static",
    "error_weighting_tf",
    "first_sample_selector",
    "identity_input",
    "make_gpc",
    "make_npgmv",
    "no_disturbance",
    "pid_tf",
    "predict_horizon",
    "predict_k_steps",
    "preview_window",
    "tf_to_ss",
    "validate_profile",
    "diverged_fraction",
    "linearise_closed_loop",
    "linearise_loop",
    "small_gain_margin",
    "spectral_radius",
    "expose_through_term",
    "relative_degree",
]
