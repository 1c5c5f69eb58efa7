"""Uncertainty sampling: reproducible, within bounds, right statistics, clear validation errors."""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning.uncertainty import (
    MonteCarloSamples,
    Support,
    make_samples,
    noise_keys,
    sample_params,
    split_samples,
    supports_of_model,
    validate_spec,
)


class Theta(NamedTuple):
    m1: jax.Array  # ()
    m2: jax.Array  # ()
    l1: jax.Array  # ()
    I1: jax.Array  # ()
    me: jax.Array  # ()
    de: jax.Array  # (2,)


NOM = Theta(
    m1=jnp.asarray(1.0),
    m2=jnp.asarray(2.0),
    l1=jnp.asarray(0.5),
    I1=jnp.asarray(0.12),
    me=jnp.asarray(3.0),
    de=jnp.asarray([0.1, 0.2]),
)

SPEC = {
    "m1": {"kind": "uniform_frac", "frac": 0.2},
    "m2": {"kind": "uniform", "low": 1.5, "high": 2.5},
    "l1": {"kind": "normal", "std": 0.05},
    "I1": {"kind": "lognormal", "sigma": 0.3},
    "me": {"kind": "choice", "values": [0.5, 1.0, 2.0]},
}

N = 20_000  # large n: statistics below hold to a few standard errors (tolerances stated)


@pytest.fixture(scope="module")
def big():
    return sample_params(NOM, SPEC, jax.random.key(0), N)


def test_reproducible_and_shapes(big):
    again = sample_params(NOM, SPEC, jax.random.key(0), N)
    for a, b in zip(big, again, strict=True):
        np.testing.assert_array_equal(a, b)
    other = sample_params(NOM, SPEC, jax.random.key(1), N)
    assert not np.array_equal(big.m1, other.m1)
    assert isinstance(big, Theta)
    assert big.m1.shape == (N,) and big.de.shape == (N, 2)
    # int seed == typed key
    s = sample_params(NOM, SPEC, 0, 10)
    np.testing.assert_array_equal(s.m1, sample_params(NOM, SPEC, jax.random.key(0), 10).m1)
    # a parameter's samples do not depend on which other parameters are uncertain
    only = sample_params(NOM, {"m1": SPEC["m1"]}, jax.random.key(0), N)
    np.testing.assert_array_equal(only.m1, big.m1)
    # unmentioned parameters stay nominal
    np.testing.assert_array_equal(big.de, np.broadcast_to(NOM.de, (N, 2)))


def test_bounds_and_statistics(big):
    # uniform ± 20 %: within [0.8, 1.2], mean 1 (se 0.115/sqrt(N) ~ 8e-4), std 0.2/sqrt(3)
    m1 = np.asarray(big.m1)
    assert m1.min() >= 0.8 and m1.max() <= 1.2
    assert abs(m1.mean() - 1.0) < 5e-3
    assert abs(m1.std() - 0.2 / np.sqrt(3)) < 3e-3
    m2 = np.asarray(big.m2)
    assert m2.min() >= 1.5 and m2.max() <= 2.5 and abs(m2.mean() - 2.0) < 1e-2
    l1 = np.asarray(big.l1)
    assert abs(l1.mean() - 0.5) < 2e-3 and abs(l1.std() - 0.05) < 2e-3
    # log-normal: median = nominal, log-std = sigma
    I1 = np.asarray(big.I1)
    assert np.all(I1 > 0)
    assert abs(np.median(I1) / 0.12 - 1) < 2e-2
    assert abs(np.log(I1).std() - 0.3) < 1e-2
    # choice: only the given values, roughly equal frequencies (se ~ 3.3e-3)
    me = np.asarray(big.me)
    vals, counts = np.unique(me, return_counts=True)
    np.testing.assert_array_equal(vals, [0.5, 1.0, 2.0])
    np.testing.assert_allclose(counts / N, 1 / 3, atol=2e-2)


def test_more_kinds():
    key = jax.random.key(3)
    spec = {
        "m1": {"kind": "normal", "std": 0.5, "mean": 2.0, "low": 1.5, "high": 3.0},
        "me": {"kind": "choice", "values": [1.0, 2.0], "probs": [0.9, 0.1]},
        "de": {"kind": "uniform_frac", "frac": [0.1, 0.5]},  # per-element fraction
        "m2": {"kind": "fixed", "value": 7.0},
        "l1": {"kind": "fixed"},
    }
    s = sample_params(NOM, spec, key, N)
    assert float(s.m1.min()) >= 1.5 and float(s.m1.max()) <= 3.0
    assert abs(float(jnp.mean(s.me == 1.0)) - 0.9) < 2e-2
    de = np.asarray(s.de)
    assert np.all(np.abs(de / np.asarray(NOM.de) - 1) <= np.array([0.1, 0.5]) + 1e-12)
    assert de[:, 1].std() > 3 * de[:, 0].std()
    np.testing.assert_array_equal(s.m2, 7.0)
    np.testing.assert_array_equal(s.l1, 0.5)
    # float32 nominal -> float32 samples; mapping nominal -> mapping
    nom32 = {"a": jnp.asarray(1.0, jnp.float32), "b": np.float32(2.0)}
    s32 = sample_params(nom32, {"a": {"kind": "lognormal", "sigma": 0.1}}, key, 5)
    assert isinstance(s32, dict) and s32["a"].dtype == jnp.float32 and s32["b"].shape == (5,)


@pytest.mark.parametrize(
    "spec, msg",
    [
        (
            {"m1": {"kind": "uniform_frac", "frac": 1.5}},
            r"uncertainty\.m1\.frac: expected float in \(0, 1\) \(use kind: fixed for a constant\), got 1\.5",
        ),
        (
            {"m1": {"kind": "uniform_frac", "frac": "0.2"}},
            r"uncertainty\.m1\.frac: expected float in \(0, 1\), got '0\.2' \(str\)",
        ),
        ({"m1": {"kind": "uniform_frac"}}, r"uncertainty\.m1\.frac: required for kind"),
        (
            {"m1": {"kind": "uniform_frac", "frac": 0.1, "fracc": 1}},
            r"uncertainty\.m1\.fracc: unknown field for kind 'uniform_frac'",
        ),
        ({"m1": {"kind": "gaussian", "std": 1}}, r"uncertainty\.m1\.kind: expected one of"),
        ({"m1": {"frac": 0.1}}, r"uncertainty\.m1\.kind: required"),
        ({"zz": {"kind": "fixed"}}, r"uncertainty\.zz: unknown parameter"),
        (
            {"m2": {"kind": "uniform", "low": 2.0, "high": 1.0}},
            r"uncertainty\.m2\.high: expected high > low",
        ),
        ({"l1": {"kind": "normal", "std": -0.1}}, r"uncertainty\.l1\.std: expected float > 0"),
        (
            {"l1": {"kind": "normal", "std": 0.0}},
            r"uncertainty\.l1\.std: expected float > 0 \(use kind: fixed",
        ),
        ({"l1": {"kind": "normal", "std": True}}, r"uncertainty\.l1\.std: expected float > 0"),
        (
            {"m2": {"kind": "uniform", "low": 1.0, "high": 1.0}},
            r"uncertainty\.m2\.high: expected high > low, got low=1\.0, high=1\.0 \(use kind: fixed",
        ),
        (
            {"m1": {"kind": "uniform_frac", "frac": 0.0}},
            r"uncertainty\.m1\.frac: expected float in \(0, 1\)",
        ),
        (
            {"I1": {"kind": "lognormal", "sigma": float("nan")}},
            r"uncertainty\.I1\.sigma: expected float > 0 \(finite\)",
        ),
        (
            {"me": {"kind": "choice", "values": []}},
            r"uncertainty\.me\.values: expected a non-empty list",
        ),
        (
            {"me": {"kind": "choice", "values": [1.0, 2.0], "probs": [0.5, -0.1]}},
            r"uncertainty\.me\.probs: expected non-negative probabilities with a positive sum",
        ),
        (
            {"me": {"kind": "choice", "values": [1.0, 2.0], "probs": [0.0, 0.0]}},
            r"uncertainty\.me\.probs: expected non-negative probabilities with a positive sum",
        ),
        (
            {"de": {"kind": "choice", "values": [1.0, 2.0]}},
            r"uncertainty\.de\.values: each value must have the parameter's shape \(2,\)",
        ),
        (
            {"de": {"kind": "uniform_frac", "frac": [0.1, 0.2, 0.3]}},
            r"uncertainty\.de\.frac: shape \(3,\) does not broadcast",
        ),
        ({"m1": 0.2}, r"uncertainty\.m1: expected a mapping"),
    ],
)
def test_validation_messages(spec, msg):
    with pytest.raises(ValueError, match=msg):
        validate_spec(spec, NOM)


def test_validation_needs_nominal_context():
    neg = NOM._replace(I1=jnp.asarray(-1.0))
    with pytest.raises(ValueError, match=r"uncertainty\.I1\.kind: lognormal needs a positive"):
        sample_params(neg, {"I1": {"kind": "lognormal", "sigma": 0.1}}, 0, 3)
    with pytest.raises(ValueError, match=r"uncertainty\.n: expected int >= 1, got 0"):
        sample_params(NOM, SPEC, 0, 0)
    # without a nominal the spec alone is still checked
    validate_spec(SPEC)


def test_split_and_noise_keys():
    mc = make_samples(NOM, SPEC, jax.random.key(5), 10)
    assert isinstance(mc, MonteCarloSamples) and mc.noise_key.shape == (10,)
    np.testing.assert_array_equal(
        jax.random.key_data(mc.noise_key), jax.random.key_data(noise_keys(jax.random.key(5), 10))
    )
    # distinct noise keys per sample
    assert len({tuple(np.asarray(k).ravel()) for k in jax.random.key_data(mc.noise_key)}) == 10
    train, held = split_samples(mc, 6, 3)
    assert train.theta.m1.shape == (6,) and held.theta.de.shape == (3, 2)
    np.testing.assert_array_equal(held.theta.m1, mc.theta.m1[6:9])
    np.testing.assert_array_equal(
        jax.random.key_data(held.noise_key), jax.random.key_data(mc.noise_key[6:9])
    )
    with pytest.raises(ValueError, match=r"split_samples: n_train \+ n_heldout = 11 exceeds"):
        split_samples(mc, 8, 3)
    with pytest.raises(ValueError, match=r"split_samples\.n_train: expected int >= 1"):
        split_samples(mc, 0, 3)


POSITIVE = {n: Support(0.0) for n in ("m1", "m2", "l1", "I1", "me")}


@pytest.mark.parametrize(
    "spec, msg",
    [
        (
            {"me": {"kind": "normal", "std": 5.0}},
            r"uncertainty\.me\.kind: a normal distribution can leave me's support \(> 0\)",
        ),
        (
            {"me": {"kind": "normal", "std": 5.0, "low": -1.0}},
            r"uncertainty\.me\.low: expected a value > 0 \(me's support\), got -1",
        ),
        (
            {"m2": {"kind": "uniform", "low": -1.0, "high": 1.0}},
            r"uncertainty\.m2\.low: expected a value > 0 \(m2's support\), got -1",
        ),
        (
            {"me": {"kind": "choice", "values": [1.0, 0.0]}},
            r"uncertainty\.me\.values\.1: expected a value > 0",
        ),
        ({"me": {"kind": "fixed", "value": -2.0}}, r"uncertainty\.me\.value: expected a value > 0"),
    ],
)
def test_support_rules(spec, msg):
    with pytest.raises(ValueError, match=msg):
        validate_spec(spec, NOM, POSITIVE)


def test_support_aware_draws_stay_inside_and_probs_are_normalised():
    """The issue-12 reproducers: a normal on a mass needs truncation (then no draw leaves the
    support), and choice probabilities [1, 1] are normalised to [0.5, 0.5]."""
    spec = {
        "me": {"kind": "normal", "std": 5.0, "low": 0.5},
        "m1": {"kind": "choice", "values": [1.5, 2.0], "probs": [1, 1]},
    }
    s = sample_params(NOM, spec, jax.random.key(4), 4000, POSITIVE)
    assert float(s.me.min()) >= 0.5
    assert abs(float(jnp.mean(s.m1 == 1.5)) - 0.5) < 0.04  # 4000 draws: 5 standard errors
    d = validate_spec(spec, NOM, POSITIVE)["m1"]
    np.testing.assert_allclose(d.fields["probs"], [0.5, 0.5], rtol=0, atol=1e-15)


def test_supports_from_a_pydantic_model():
    from pydantic import BaseModel, Field

    class P(BaseModel):
        mass: float = Field(1.0, gt=0)
        damping: float = Field(0.0, ge=0, le=3)
        angle: float = 0.0

    sup = supports_of_model(P)
    assert sup["mass"] == Support(0.0, math.inf, False, False)
    assert sup["damping"] == Support(0.0, 3.0, True, True)
    assert sup["angle"] == Support()
    assert bool(sup["damping"].contains(3.0)) and not bool(sup["mass"].contains(0.0))
