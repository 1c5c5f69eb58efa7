"""The API reference ``docs/api.md``, generated from the docstrings (``npgmv api``).

One section per module of the public API, in the order a user meets them when tuning their own
plant: the engine (models, weightings, controllers, closed loops, stability), plants (the
description, the registry, plants from ODEs and LTI data), tuning (uncertainty, PID-derived
weights, candidates, search, objectives, refinement) and the experiments layer (configs, the
builder, run / tune / sweep). Each entry gives the signature and the docstring's first paragraph;
the docstrings themselves carry the shapes. A test checks that ``docs/api.md`` is up to date.
"""

from __future__ import annotations

import importlib
import inspect

__all__ = ["MODULES", "api_markdown"]

MODULES: dict[str, tuple[str, ...] | None] = {
    "npgmv_jax": None,  # its __all__
    "npgmv_jax.closed_loop": ("ClosedLoop", "sim_params", "SimParams", "Metrics", "batched"),
    "npgmv_jax.baselines": ("make_pid",),
    "npgmv_jax.control.lean": ("compile_step", "LeanStep", "Packer"),
    "npgmv_jax.constraints": ("make_limits", "Limits"),
    "npgmv_jax.stability": (
        "linearise_loop",
        "linearise_closed_loop",
        "spectral_radius",
        "small_gain_margin",
        "transmission_zeros",
        "inverse_condition",
        "controller_inverse_condition",
    ),
    "npgmv_jax.plants": None,
    "npgmv_jax.plants.from_ode": ("from_ode", "exact_factorisation", "model_relative_degree"),
    "npgmv_jax.plants.lti": ("c2d", "lti_ss", "lti_tf"),
    "npgmv_jax.plants.quadruple_tank": ("build_quadruple_tank", "QuadrupleTankConfigParams"),
    "npgmv_jax.plants.arm": ("arm_model", "arm_plant", "ArmConfigParams"),
    "tuning.uncertainty": (
        "sample_params",
        "make_samples",
        "split_samples",
        "validate_spec",
        "Support",
        "supports_of_model",
    ),
    "tuning.pid": ("pid_gains", "pid_weights", "pid_start_weights", "pid_row_scale"),
    "tuning.screen": ("screen_delay_free", "screen_strict", "hit_rate"),
    "tuning.candidates": ("make_candidates", "register_family", "pid_candidates", "gpc_candidates"),
    "tuning.search": ("run_search", "rank_candidates", "load_search"),
    "tuning.objectives": ("robust_objective", "rollout_metrics"),
    "tuning.refine": ("refine",),
    "experiments.config": (
        "load_config",
        "validate_config",
        "apply_overrides",
        "resolve",
        "plant_of",
        "variant_configs",
    ),
    "experiments.build": (
        "build_study",
        "build_controller",
        "register_controller",
        "closed_loop",
        "sim_params_for",
        "draw_samples",
        "weights_to_config",
    ),
    "experiments.run": ("run_study",),
    "experiments.tune": ("run_tune",),
    "experiments.sweep": ("run_sweep",),
    "experiments.findings": ("register_findings",),
    "experiments.reference": ("register_reference", "reference_signal"),
}


def _first_paragraph(doc: str | None) -> str:
    if not doc:
        return "(no docstring)"
    text = inspect.cleandoc(doc)
    return text.split("\n\n")[0].replace("\n", " ")


def _signature(obj) -> str:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return ""
    empty = inspect.Parameter.empty
    params = [p.replace(annotation=empty) for p in sig.parameters.values()]
    text = str(sig.replace(parameters=params, return_annotation=inspect.Signature.empty))
    return text if len(text) < 200 else text[:197] + "..."


def api_markdown() -> str:
    """The reference as Markdown (the modules of :data:`MODULES`)."""
    parts = [
        "# API reference (generated)\n",
        "Generated from the docstrings by `npgmv api`; do not edit by hand. Shapes and the details "
        "are in each docstring (`help(...)`). The algorithm is in `docs/algorithm.md`, the config "
        "fields in `docs/config.md`.\n",
    ]
    for modname, names in MODULES.items():
        mod = importlib.import_module(modname)
        names = tuple(getattr(mod, "__all__", ())) if names is None else names
        parts.append(f"## `{modname}`\n\n{_first_paragraph(mod.__doc__)}\n")
        for name in names:
            obj = getattr(mod, name)
            kind = "class" if inspect.isclass(obj) else "function" if callable(obj) else "value"
            sig = _signature(obj) if kind != "value" else ""
            parts.append(f"- `{name}{sig}` ({kind}): {_first_paragraph(obj.__doc__)}")
        parts.append("")
    return "\n".join(parts) + "\n"
