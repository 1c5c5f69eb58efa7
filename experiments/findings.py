"""Findings: the qualitative claims a study checks on its results (a registry by name).

A finding set is a function ``(stats, plants) -> {key: Finding}`` where ``stats`` maps a result key
(``"pd"``, ``"npgmv"``, ``"npgmv@P+"``, ...) to per-sample arrays in display units and ``plants``
maps each variant (None without variants) to its plant:

- ``rms_error`` (S, r), ``std_control`` (S, m), ``diverged`` (S,) bool, ``clipped_fraction`` (S, m).

Each finding is evaluated per Monte-Carlo sample (a nominal study has one sample): ``held`` is
``fraction_held >= THRESHOLD`` (a majority of the samples), ``evidence`` gives the numbers (the
means over non-diverged samples). A finding whose controllers are missing is left out.
``StudyConfig.findings: auto`` picks the set registered under the plant's name.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

__all__ = ["THRESHOLD", "evaluate_findings", "finding", "register_findings", "finding_set"]

THRESHOLD = 0.5
"""A Monte-Carlo finding holds when it holds on more than this fraction of the samples... or on
exactly it: ``fraction_held >= THRESHOLD``."""

_SETS: dict[str, Callable] = {}


def register_findings(name: str, fn: Callable) -> None:
    """Register a finding set ``fn(stats, plants) -> {key: finding dict}`` under ``name``."""
    _SETS[name] = fn


def finding_set(name: str | None, plant_name: str) -> Callable | None:
    """The finding set of a config's ``findings`` field (``auto``: the plant's, if any)."""
    if name is None:
        return None
    if name == "auto":
        return _SETS.get(plant_name)
    if name not in _SETS:
        raise ValueError(f"findings: expected one of {sorted(_SETS)} or 'auto', got {name!r}")
    return _SETS[name]


def finding(statement: str, per_sample, evidence: str) -> dict:
    """A finding from its per-sample truth values (S,)."""
    per_sample = np.asarray(per_sample, bool).reshape(-1)
    frac = float(np.mean(per_sample)) if per_sample.size else float("nan")
    return {
        "statement": statement,
        "held": bool(per_sample.size and frac >= THRESHOLD),
        "fraction_held": frac,
        "n_samples": int(per_sample.size),
        "evidence": evidence,
    }


def _mean(a, ok=None):
    a = np.asarray(a, float)
    if ok is not None:
        a = a[np.asarray(ok, bool)]
    return float(np.mean(a)) if a.size else float("nan")


def evaluate_findings(
    name: str | None, plants: Mapping, stats: Mapping[str, Mapping[str, Any]]
) -> dict[str, dict]:
    """The findings of set ``name`` (or the plant's with ``auto``) on ``stats``."""
    plant = next(iter(plants.values()))
    fn = finding_set(name, plant.name)
    return {} if fn is None else fn(stats, plants)


# ---------------------------------------------------------------------------------------------
# The two-link arm: the patterns of the paper's Table 1


def arm_table1(stats: Mapping[str, Mapping[str, Any]], plants) -> dict[str, dict]:
    """The seven patterns of the paper's Table 1 (PD, unconstrained and constrained NPGMV).

    Keys: ``npgmv_beats_pd_q1``, ``npgmv_more_torque_than_pd``, ``npgmv_q2_worse_than_pd``,
    ``constrained_cuts_torque_spread``, ``constrained_trades_q1_for_q2``,
    ``pd_unstable_with_rate_limits`` (the ``pd_limited`` copy diverges), ``constrained_stable``.
    A sample where a compared controller diverged counts as "not held" for comparisons of its
    statistics (a diverged loop has no meaningful RMS).
    """
    out: dict[str, dict] = {}
    plant = next(iter(plants.values()))
    pd, nu, nc = stats.get("pd"), stats.get("npgmv"), stats.get("npgmv_constrained")
    yq1, yq2 = plant.outputs[0].label, plant.outputs[1].label

    def ok(*s):
        return np.all([~np.asarray(x["diverged"], bool) for x in s], axis=0)

    def torque(s):
        return np.sum(np.asarray(s["std_control"], float), axis=-1)

    if pd is not None and nu is not None:
        both = ok(pd, nu)
        a, b = np.asarray(nu["rms_error"])[:, 0], np.asarray(pd["rms_error"])[:, 0]
        out["npgmv_beats_pd_q1"] = finding(
            "NPGMV tracks q1 with a lower RMS error than PD",
            both & (a < b),
            f"RMS {yq1}: NPGMV {_mean(a, both):.3f} vs PD {_mean(b, both):.3f}",
        )
        ta, tb = torque(nu), torque(pd)
        out["npgmv_more_torque_than_pd"] = finding(
            "NPGMV uses more torque than PD (sum of torque std)",
            both & (ta > tb),
            f"sum of torque std: NPGMV {_mean(ta, both):.2f} vs PD {_mean(tb, both):.2f} N m",
        )
        a2, b2 = np.asarray(nu["rms_error"])[:, 1], np.asarray(pd["rms_error"])[:, 1]
        out["npgmv_q2_worse_than_pd"] = finding(
            "q2 is tracked worse under NPGMV than under PD",
            both & (a2 > b2),
            f"RMS {yq2}: NPGMV {_mean(a2, both):.3f} vs PD {_mean(b2, both):.3f}",
        )
    if nu is not None and nc is not None:
        both = ok(nu, nc)
        tu, tc = torque(nu), torque(nc)
        out["constrained_cuts_torque_spread"] = finding(
            "constrained NPGMV cuts the torque spread of unconstrained NPGMV",
            both & (tc < tu),
            f"sum of torque std: constrained {_mean(tc, both):.2f} vs unconstrained "
            f"{_mean(tu, both):.2f} N m",
        )
        e_u, e_c = np.asarray(nu["rms_error"]), np.asarray(nc["rms_error"])
        trade = both & (e_c[:, 0] > e_u[:, 0]) & (e_c[:, 1] < e_u[:, 1])
        out["constrained_trades_q1_for_q2"] = finding(
            "the constrained solution tracks q1 worse and q2 better than the unconstrained one",
            trade,
            f"RMS {yq1}: {_mean(e_c[:, 0], both):.3f} vs {_mean(e_u[:, 0], both):.3f}; "
            f"RMS {yq2}: {_mean(e_c[:, 1], both):.3f} vs {_mean(e_u[:, 1], both):.3f} "
            "(constrained vs unconstrained)",
        )
        div = np.asarray(nc["diverged"], bool)
        out["constrained_stable"] = finding(
            "constrained NPGMV stays stable with the rate limits",
            ~div,
            f"diverged fraction {float(np.mean(div)):.2f}",
        )
    if "pd_limited" in stats:
        div = np.asarray(stats["pd_limited"]["diverged"], bool)
        out["pd_unstable_with_rate_limits"] = finding(
            "the PD loop loses stability with the predictive controllers' rate limits",
            div,
            f"diverged fraction {float(np.mean(div)):.2f}",
        )
    return out


register_findings("two_link_arm", arm_table1)


# ---------------------------------------------------------------------------------------------
# Published numbers shown beside a study's own (by plant name)

REFERENCE_TABLES: dict[str, dict] = {
    "two_link_arm": {
        "source": "the paper's Table 1 (units not given there)",
        "columns": ("RMS err q1", "RMS err q2", "std tau1", "std tau2"),
        "rows": {
            "pd": (12.20, 4.21, 240.45, 146.90),
            "npgmv": (8.10, 6.90, 517.48, 313.59),
            "npgmv_constrained": (12.75, 1.27, 206.23, 243.84),
        },
    }
}
"""Reference rows shown beside the study's table: plant name -> {source, columns, rows}."""


# ---------------------------------------------------------------------------------------------
# The quadruple tank: minimum-phase P- against non-minimum-phase P+


def _sum_rms(s):
    return np.sum(np.asarray(s["rms_error"], float), axis=-1)


def quadruple_tank(stats: Mapping[str, Mapping[str, Any]], plants) -> dict[str, dict]:
    """Findings of the quadruple-tank study (keys ``<controller>@P-`` / ``@P+``).

    ``pi_loses_performance_at_p_plus``: the decentralised PI's summed RMS level error is larger
    at P+ than at P-. ``weighted_n0_stable_at_p_plus``: at N = 0 the NPGMV law with a control
    weighting (``npgmv_n0``) stays bounded at P+ while the zero-weighting, minimum-variance-like
    law (``mv_n0``) diverges. ``n_positive_at_p_plus``: GPC and NPGMV with N > 0 both stay
    bounded at P+ (reported either way). ``constrained_stable``: the constrained NPGMV stays
    bounded at both points.
    """
    out: dict[str, dict] = {}

    def get(k):
        return stats.get(k)

    pm, pp = get("pi@P-"), get("pi@P+")
    if pm is not None and pp is not None:
        ok = ~np.asarray(pm["diverged"], bool) & ~np.asarray(pp["diverged"], bool)
        a, b = _sum_rms(pp), _sum_rms(pm)
        out["pi_loses_performance_at_p_plus"] = finding(
            "the decentralised PI tracks worse at P+ (non-minimum phase) than at P-",
            np.asarray(pp["diverged"], bool) | (ok & (a > b)),
            f"sum of RMS level errors: P+ {_mean(a, ok):.3f} vs P- {_mean(b, ok):.3f} cm"
            + (
                f" (P+ diverged in {int(np.sum(pp['diverged']))})" if np.any(pp["diverged"]) else ""
            ),
        )
    w, mv = get("npgmv_n0@P+"), get("mv_n0@P+")
    if w is not None and mv is not None:
        dw, dm = np.asarray(w["diverged"], bool), np.asarray(mv["diverged"], bool)
        out["weighted_n0_stable_at_p_plus"] = finding(
            "at N = 0, NPGMV with a control weighting stays stable at P+ where the zero-weighting "
            "(minimum-variance-like) law does not",
            ~dw & dm,
            f"diverged: weighted {float(np.mean(dw)):.2f}, zero weighting {float(np.mean(dm)):.2f}",
        )
    g, n = get("gpc@P+"), get("npgmv@P+")
    if g is not None and n is not None:
        dg, dn = np.asarray(g["diverged"], bool), np.asarray(n["diverged"], bool)
        ok = ~dg & ~dn
        out["n_positive_at_p_plus"] = finding(
            "at N > 0, GPC and NPGMV both stay stable at P+",
            ok,
            f"diverged: GPC {float(np.mean(dg)):.2f}, NPGMV {float(np.mean(dn)):.2f}; sum of RMS "
            f"errors GPC {_mean(_sum_rms(g), ok):.3f} vs NPGMV {_mean(_sum_rms(n), ok):.3f} cm",
        )
    cons = [k for k in stats if k.startswith("npgmv_constrained@")]
    if cons:
        div = np.any([np.asarray(stats[k]["diverged"], bool) for k in cons], axis=0)
        out["constrained_stable"] = finding(
            "the constrained NPGMV stays stable at every operating point",
            ~div,
            ", ".join(f"{k}: diverged {float(np.mean(stats[k]['diverged'])):.2f}" for k in cons),
        )
    return out


register_findings("quadruple_tank", quadruple_tank)
