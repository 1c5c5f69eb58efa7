"""Model layer (docs/algorithm.md §2): the augmented system against its pieces simulated separately, and the
transfer-function helpers against ``scipy.signal.lfilter`` and the textbook PID recursion.

Every assertion states its tolerance (float64; tests/conftest.py enables x64).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from helpers import Pieces, pieces_outputs, pieces_step, random_mats, tree_allclose

from npgmv_jax.model import (
    Disturbance,
    aug_offsets,
    augment,
    control_weighting_tf,
    diagonal_tf_ss,
    error_weighting_tf,
    pid_tf,
    tf_to_ss,
)

N0, M, R, RM, NW0, ND, NW = 3, 2, 2, 3, 2, 2, 2
T_SIM = 40


def _pieces_setup(seed):
    rng = np.random.default_rng(seed)
    mats = random_mats(rng, N0, M, R, RM, NW0, radius=0.9, through=0.5, meas_through=0.5)
    Ad = np.array([[0.9, 0.2], [-0.1, 0.7]])
    dist = Disturbance(
        jnp.asarray(Ad),
        jnp.asarray(0.5 * rng.standard_normal((ND, NW))),
        jnp.asarray(rng.standard_normal((R, ND))),
        jnp.asarray(rng.standard_normal((RM, ND))),
    )
    # dynamic Pc with np = 2 (one state per channel), non-trivial feed-through Ep
    Pc = error_weighting_tf([[1.0, -0.5], [2.0, 0.3]], [[1.0, -0.7], [1.0, 0.2]], R)
    assert Pc.Ap.shape == (2, 2)
    sig = dict(
        u0d=rng.standard_normal((T_SIM, M)),  # u0(t-k): the plant's (delayed) input
        u0_init=rng.standard_normal(M),  # u0(-1-k): integrator state at t = 0
        r=rng.standard_normal((T_SIM, R)),
        d=rng.standard_normal((T_SIM, R)),
        dm=rng.standard_normal((T_SIM, RM)),
        d0=0.3 * rng.standard_normal((T_SIM, N0)),
        zeta0=rng.standard_normal((T_SIM, NW0)),
        w=rng.standard_normal((T_SIM, NW)),
        x0=rng.standard_normal(N0),
        xd=rng.standard_normal(ND),
        xp=rng.standard_normal(2),
        q_std=jnp.asarray(rng.uniform(0.5, 2.0, NW0)),
    )
    return mats, dist, Pc, sig


@pytest.mark.parametrize("beta", [0, 1])
@pytest.mark.parametrize("seed", [0, 1])
def test_augment_equals_pieces_simulated_separately(beta, seed):
    """Plant + disturbance model + weighting filter + integrator simulated one by one give the same
    ``y, ym, ep`` as the augmented system (12)-(21), sample by sample (atol = rtol = 1e-12)."""
    mats, dist, Pc, sig = _pieces_setup(seed)
    aug = augment(mats, dist, Pc, beta, D0_scale=sig["q_std"])
    ni = M if beta else 0
    n = N0 + ND + 2 + ni
    assert aug.A.shape == (n, n) and aug.B.shape == (n, M) and aug.D.shape == (n, NW0 + NW)
    assert aug.Cpa.shape == (R, n) and aug.Cm.shape == (RM, n)

    s = Pieces(
        jnp.asarray(sig["x0"]),
        jnp.asarray(sig["xd"]),
        jnp.asarray(sig["xp"]),
        jnp.asarray(sig["u0_init"]),
    )
    x = jnp.concatenate([s.x0, s.xd, s.xp] + ([s.xi] if beta else []))
    u0_prev = sig["u0_init"]
    for t in range(T_SIM):
        u0d = jnp.asarray(sig["u0d"][t])
        r_t, d_t, dm_t, d0_t = (jnp.asarray(sig[k][t]) for k in ("r", "d", "dm", "d0"))
        zeta0, w = jnp.asarray(sig["zeta0"][t]), jnp.asarray(sig["w"][t])
        # pieces
        y, ym, e, ep = pieces_outputs(mats, dist, Pc, s, u0d, r_t, d_t, dm_t)
        s = pieces_step(mats, dist, Pc, s, u0d, e, d0_t, zeta0, w, D0_scale=sig["q_std"])
        # augmented system, input Δu0(t-k)
        du0 = u0d - u0_prev if beta else u0d
        u0_prev = u0d
        dx, dp = aug_offsets(aug, N0, ND, ni, r_t, d_t, d0_t)
        ya = d_t + aug.C @ x + aug.E @ du0
        yma = dm_t + aug.Cm @ x + aug.Em @ du0
        epa = dp + aug.Cpa @ x + aug.Epa @ du0
        assert tree_allclose((ya, yma, epa), (y, ym, ep), atol=1e-12, rtol=1e-12), t
        x = aug.A @ x + aug.B @ du0 + aug.D @ jnp.concatenate([zeta0, w]) + dx
        # the augmented state is the pieces' state in the order [x0; xd; xp; xi]
        x_pieces = jnp.concatenate([s.x0, s.xd, s.xp] + ([s.xi] if beta else []))
        assert tree_allclose(x, x_pieces, atol=1e-12, rtol=1e-12), t


def _ss_response(A, B, C, D, e):
    x = np.zeros(A.shape[0])
    out = []
    for et in e:
        out.append((C @ x + D @ np.atleast_1d(et))[0])
        x = A @ x + B @ np.atleast_1d(et)
    return np.asarray(out)


TF_CASES = [
    ([1.0, 0.5, 0.2], [1.0, -0.9]),  # num longer than den
    ([0.3], [1.0, -1.2, 0.5]),  # strictly proper after the state-space split (b0 != 0 only)
    ([2.0, 1.0, 0.0, 0.0], [2.0, 0.4, 0.0]),  # normalisation den[0] = 2, trailing zeros
    ([0.0, 1.0], [1.0]),  # pure one-sample delay
    ([1.5], [1.0]),  # static gain, q = 0
    ([0.2, -0.1, 0.05], [1.0, -1.0]),  # integrator
]


@pytest.mark.parametrize("num, den", TF_CASES)
def test_tf_to_ss_matches_lfilter(num, den):
    """Observable canonical form response = ``scipy.signal.lfilter(num, den, e)`` (atol 1e-12)."""
    A, B, C, D = tf_to_ss(num, den)
    rng = np.random.default_rng(3)
    e = rng.standard_normal(60)
    np.testing.assert_allclose(
        _ss_response(A, B, C, D, e), scipy.signal.lfilter(num, den, e), atol=1e-12, rtol=0
    )


def test_tf_to_ss_order_and_errors():
    """Order ``q = max(len) - 1`` after trimming common trailing zeros; bad input raises."""
    assert tf_to_ss([2.0, 1.0, 0.0, 0.0], [2.0, 0.4, 0.0])[0].shape == (1, 1)
    assert tf_to_ss([1.0], [1.0])[0].shape == (0, 0)
    with pytest.raises(
        ValueError, match=r"den: expected a leading coefficient != 0, got \[0.0, 1.0\]"
    ):
        tf_to_ss([1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match=r"num/den: expected finite coefficients"):
        tf_to_ss([np.nan], [1.0])
    with pytest.raises(ValueError, match=r"Pc.num: expected 2 coefficient lists, got 3"):
        diagonal_tf_ss([[1.0], [1.0], [1.0]], [1.0], 2, "Pc")


def test_diagonal_weightings_per_channel_match_lfilter():
    """``error_weighting_tf`` / ``control_weighting_tf`` are block-diagonal: channel c responds to
    input c alone, as ``lfilter(num_c, den_c)`` (atol 1e-12)."""
    nums, dens = [[1.0, -0.5], [0.5, 0.2, 0.1]], [[1.0, -0.7], [1.0, -0.3, 0.02]]
    rng = np.random.default_rng(4)
    e = rng.standard_normal((50, 2))
    for W in (error_weighting_tf(nums, dens, 2), control_weighting_tf(nums, dens, 2)):
        A, B, C, D = (np.asarray(a) for a in W)
        assert A.shape == (3, 3) and D.shape == (2, 2)
        x = np.zeros(3)
        out = []
        for et in e:
            out.append(C @ x + D @ et)
            x = A @ x + B @ et
        out = np.asarray(out)
        for c in range(2):
            np.testing.assert_allclose(
                out[:, c], scipy.signal.lfilter(nums[c], dens[c], e[:, c]), atol=1e-12, rtol=0
            )


@pytest.mark.parametrize("tf", [0.0, 0.03])
def test_pid_tf_matches_textbook_difference_equation(tf):
    """``pid_tf`` = textbook discrete PID, via ``tf_to_ss`` and via ``lfilter`` (atol 1e-12).

    Textbook (backward Euler): ``I(t) = I(t-1) + ki Ts e(t)``,
    ``D(t) = (tf D(t-1) + kd (e(t) - e(t-1))) / (Ts + tf)`` (``tf = 0``: ``kd Δe / Ts``),
    ``u = kp e + I + D``; for ``tf = 0`` also the velocity form
    ``Δu = kp Δe + ki Ts e + kd (e - 2 e(t-1) + e(t-2)) / Ts``.
    """
    kp, ki, kd, Ts = 1.7, 0.9, 0.25, 0.1
    num, den = pid_tf(kp, ki, kd, Ts, tf)
    rng = np.random.default_rng(5)
    e = rng.standard_normal(80)
    I = D = e1 = e2 = u1 = 0.0
    u_ref, u_vel = [], []
    for et in e:
        I += ki * Ts * et
        D = (tf * D + kd * (et - e1)) / (Ts + tf)
        u_ref.append(kp * et + I + D)
        u1 = u1 + kp * (et - e1) + ki * Ts * et + kd * (et - 2 * e1 + e2) / Ts
        u_vel.append(u1)
        e2, e1 = e1, et
    u_ref = np.asarray(u_ref)
    np.testing.assert_allclose(scipy.signal.lfilter(num, den, e), u_ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(_ss_response(*tf_to_ss(num, den), e), u_ref, atol=1e-12, rtol=0)
    if tf == 0.0:
        np.testing.assert_allclose(u_ref, np.asarray(u_vel), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match=r"Ts: expected float > 0, got 0"):
        pid_tf(kp, ki, kd, 0)
    with pytest.raises(ValueError, match=r"tf: expected float >= 0, got -0.1"):
        pid_tf(kp, ki, kd, Ts, -0.1)
