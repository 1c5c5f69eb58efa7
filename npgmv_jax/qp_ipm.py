"""The interior-point core of :mod:`npgmv_jax.qp` (docs/algorithm.md §7): primal values by a
primal-dual method with Mehrotra's predictor-corrector (:func:`_ipm`), derivatives by the KKT
system at the active set found (:func:`_solve`, a ``custom_jvp``). The problem, the sign
convention of the multipliers, the scaling and the simple-bounds form are described in
:mod:`npgmv_jax.qp`, whose functions are the public entry points.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

SOLVED, MAX_ITER, INFEASIBLE = 0, 1, 2
S0_WARM = 1e-2  # least slack / dual when warm-started from (x, y != 0); 1 otherwise


# ------------------------------------------------------------------------------------------------
# Interior point core (primal values only; derivatives come from the custom_jvp below).


class _IPState(NamedTuple):
    x: jax.Array  # (n,)
    s: jax.Array  # (2, mc) slacks [G x - lo; hi - G x] >= 0 (1 on an infinite side)
    z: jax.Array  # (2, mc) duals of the [lower; upper] sides (0 on an infinite side; an equality
    #   row's free multiplier in z[1])
    k: jax.Array  # () int32 iterations taken
    done: jax.Array  # () bool converged (or stopped on a non-finite step)
    bad: jax.Array  # () bool a non-finite step was seen


def _max_step(v, dv, mask):
    """Largest alpha in (0, 1] with v + alpha dv >= 0 on the masked entries."""
    ratio = jnp.where(mask & (dv < 0), -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))


def _row_products(G, ident):
    """``(Gmul, GTmul, GWG)``: ``v -> G v``, ``v -> G' v``, ``w -> G' diag(w) G``; ``ident``: G is
    the identity (simple bounds on x, static) and the products are skipped."""
    if ident:
        return (lambda v: v), (lambda v: v), jnp.diag
    return (lambda v: G @ v), (lambda v: G.T @ v), (lambda w: (G.T * w) @ G)


def _ipm(H, g, G, lo, hi, xw, yw, iters, tol, warm_x, warm_y, ident=False):
    """The interior point iterations; ``(x, y, stats)`` with ``stats = [status, iterations,
    row violation, dual residual]``. The two sides of the rows are stacked ((2, mc): lower,
    upper; sign ``sg = [-1, +1]``) so that each elementwise step is one operation on both."""
    dtype = g.dtype
    n, mc = g.shape[0], lo.shape[0]
    eps = jnp.finfo(dtype).eps
    fin_l, fin_u = jnp.isfinite(lo), jnp.isfinite(hi)
    infeasible_bounds = jnp.any(fin_l & fin_u & (lo > hi))
    eq = fin_l & fin_u & (lo == hi)  # equality rows: free multiplier (kept in z[1]), no slacks
    m2 = jnp.stack([fin_l & ~eq, fin_u & ~eq])  # (2, mc) inequality sides
    eq2 = jnp.stack([jnp.zeros_like(eq), eq])
    # [-1; +1] built by operations, not a constant array: an array constant would be closed over
    # by the box solver's custom_vmap, which a vmapped lax.cond around it cannot batch
    sg = jnp.where(jnp.arange(2)[:, None] == 0, -1.0, 1.0).astype(dtype)
    lo0, hi0 = jnp.where(fin_l, lo, 0.0), jnp.where(fin_u, hi, 0.0)

    # --- scaling: rows of G to unit inf-norm, cost to unit mean diagonal
    if ident:
        rs = jnp.ones(mc, dtype)
        Gs = None
    else:
        rn = jnp.max(jnp.abs(G), axis=1, initial=0.0)
        rs = jnp.where(rn > 0, 1.0 / jnp.where(rn > 0, rn, 1.0), 1.0)  # (mc,)
        Gs = G * rs[:, None]
    Gmul, GTmul, GWG = _row_products(Gs, ident)
    bnd = jnp.stack([lo0 * rs, hi0 * rs])  # (2, mc) scaled bounds
    hd = jnp.mean(jnp.abs(jnp.diag(H))) if n else jnp.ones((), dtype)
    cs = 1.0 / jnp.where(hd > 0, hd, 1.0)
    Hs, gs = H * cs, g * cs
    reg = 10 * eps * jnp.eye(n, dtype=dtype)
    nfin = jnp.maximum(jnp.sum(m2), 1).astype(dtype)
    bscale = 1.0 + jnp.max(jnp.abs(bnd), initial=0.0)
    dscale = 1.0 + jnp.max(jnp.abs(gs), initial=0.0)

    # --- starting point
    if warm_x:
        x = xw
    else:
        x = jsl.cho_solve(jsl.cho_factor(Hs + reg), -gs)
    Gx = Gmul(x)
    if warm_y:
        ys = yw * cs / rs  # scaled multipliers
        z0 = jnp.maximum(sg * ys, 0.0)  # [max(-ys, 0); max(ys, 0)]
    else:
        ys, z0 = jnp.zeros(mc, dtype), jnp.zeros((2, mc), dtype)
    # least slack / dual at the start; an all-zero multiplier warm start (e.g. the previous step
    # needed no QP) starts like the moves-only warm start
    s0 = jnp.where(jnp.any(yw != 0), S0_WARM, 1.0) if (warm_x and warm_y) else 1.0
    s = jnp.where(m2, jnp.maximum(-sg * (Gx - bnd), s0), 1.0)  # [Gx - lo; hi - Gx]
    z = jnp.where(m2, jnp.maximum(z0, s0), jnp.where(eq2, ys, 0.0))
    floor = eps * eps  # keeps slacks and duals > 0 (0.99 of the step to the boundary)
    # Primal regularisation delta: each side's Newton row reads G dx -+ ds = -r_p +- delta dz, so
    # the weights W = z / (s + delta z) <= 1 / delta stay bounded (Cholesky-safe in float32) and
    # equality rows get W = 1 / delta with a free multiplier. The residuals are exact, so this only
    # slows the final convergence by a factor ~ delta ||G H^-1 G'||.
    delta = 1e-2 * jnp.sqrt(eps)
    mu_tol = 1e-3 * tol  # complementarity governs the accuracy of x: ask for more

    def residuals(st):
        """Dual residual, side residuals [Gx - s - lo; Gx + s - hi], equality residual, mean
        complementarity, scaled primal and dual residual norms."""
        Gx = Gmul(st.x)
        rd = Hs @ st.x + gs + GTmul(st.z[1] - st.z[0])
        rp = jnp.where(m2, Gx + sg * st.s - bnd, 0.0)
        rpe = jnp.where(eq, Gx - bnd[1], 0.0)
        mu = jnp.sum(jnp.where(m2, st.s * st.z, 0.0)) / nfin
        pres = jnp.maximum(jnp.max(jnp.abs(rp), initial=0.0), jnp.max(jnp.abs(rpe), initial=0.0))
        dres = jnp.max(jnp.abs(rd), initial=0.0) / dscale
        return rd, rp, rpe, mu, pres / bscale, dres

    def newton(st, K_chol, W, sz, rd, rp, rpe, rc):
        c = jnp.where(m2, (st.z * rp - sg * rc) / sz, jnp.where(eq2, rpe / delta, 0.0))
        dx = jsl.cho_solve(K_chol, -rd - GTmul(c[0] + c[1]))
        Gdx = Gmul(dx)
        dz = jnp.where(m2 | eq2, sg * (W * Gdx + c), 0.0)
        ds = jnp.where(m2, -sg * (Gdx + rp) + delta * dz, 0.0)
        return dx, ds, dz

    def step_len(st, ds, dz):  # one reduction over slacks and duals
        return _max_step(jnp.stack([st.s, st.z]), jnp.stack([ds, dz]), m2[None])

    def body(st):
        rd, rp, rpe, mu, pres, dres = residuals(st)
        conv = (pres < tol) & (dres < tol) & (mu < mu_tol)
        sz = st.s + delta * st.z
        W = jnp.where(m2, st.z / sz, jnp.where(eq2, 1.0 / delta, 0.0))
        K_chol = jsl.cho_factor(Hs + GWG(W[0] + W[1]) + reg)
        # predictor (affine scaling)
        rc = st.s * st.z
        dx, ds, dz = newton(st, K_chol, W, sz, rd, rp, rpe, rc)
        a = step_len(st, ds, dz)
        mu_aff = jnp.sum(jnp.where(m2, (st.s + a * ds) * (st.z + a * dz), 0.0)) / nfin
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny)) ** 3, 0.0, 1.0)
        # corrector
        rc = jnp.where(m2, rc + ds * dz - sigma * mu, 0.0)
        dx, ds, dz = newton(st, K_chol, W, sz, rd, rp, rpe, rc)
        a = 0.99 * step_len(st, ds, dz)
        x_n = st.x + a * dx
        s_n = jnp.where(m2, jnp.maximum(st.s + a * ds, floor), 1.0)
        z_n = jnp.where(m2, jnp.maximum(st.z + a * dz, floor), jnp.where(eq2, st.z + a * dz, 0.0))
        finite = jnp.all(jnp.isfinite(x_n)) & jnp.all(jnp.isfinite(s_n + z_n))
        keep = conv | ~finite
        return _IPState(
            x=jnp.where(keep, st.x, x_n),
            s=jnp.where(keep, st.s, s_n),
            z=jnp.where(keep, st.z, z_n),
            k=st.k + jnp.where(keep, 0, 1).astype(jnp.int32),
            done=keep,
            bad=st.bad | ~finite,
        )

    st = _IPState(x, s, z, jnp.zeros((), jnp.int32), jnp.zeros((), bool), jnp.zeros((), bool))
    st = jax.lax.while_loop(lambda s: (s.k < iters) & ~s.done, body, st)
    rd, rp, rpe, mu, pres, dres = residuals(st)
    conv = (pres < tol) & (dres < tol) & (mu < mu_tol)

    x = st.x
    y = (st.z[1] - st.z[0]) * rs / cs  # unscaled multipliers, OSQP convention
    Gx_u, GTy = (x, y) if ident else (G @ x, G.T @ y)
    viol = jnp.max(jnp.maximum(jnp.maximum(lo - Gx_u, Gx_u - hi), 0.0), initial=0.0)
    dres_u = jnp.max(jnp.abs(H @ x + g + GTy), initial=0.0) / (
        1.0 + jnp.max(jnp.abs(g), initial=0.0)
    )
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
    # A non-finite step stops the loop at the last finite iterate; it counts as a failure only if
    # that iterate has not converged.
    failed = ~finite | (~conv & (st.bad | (pres > jnp.sqrt(tol))))
    status = jnp.where(infeasible_bounds | failed, INFEASIBLE, jnp.where(conv, SOLVED, MAX_ITER))
    stats = jnp.stack(
        [status.astype(dtype), st.k.astype(dtype), viol.astype(dtype), dres_u.astype(dtype)]
    )
    return x, y, stats


# ------------------------------------------------------------------------------------------------
# Implicit differentiation at the active set.


@partial(jax.custom_jvp, nondiff_argnums=(8, 9, 10, 11, 12, 13))
def _solve(H, g, G, lo, hi, xw, yw, xg, iters, tol, warm_x, warm_y, ident=False, guess=False):
    """The primal solve: the interior-point method, or on a box (``ident``) the active-set
    method of :mod:`npgmv_jax.qp_box` (first active set from ``xg`` when ``guess``) with the
    interior-point method as its fallback."""
    if ident:
        from npgmv_jax.qp_box import box_solver  # imports this module

        return box_solver(iters, tol, warm_x, warm_y, guess)(H, g, G, lo, hi, xw, yw, xg)
    return _ipm(H, g, G, lo, hi, xw, yw, iters, tol, warm_x, warm_y, ident)


def active_set(G, lo, hi, x, y):
    """Active rows at a solution: ``(act_lo, act_hi)`` bool (mc,) each.

    A side is active when its multiplier exceeds its slack (the interior-point indicator), which is
    scale-consistent: inactive multipliers are ``O(mu / slack)``. An equality row is active on the
    side its multiplier's sign selects, so its bound derivative goes to ``hi`` (``y >= 0``) or
    ``lo`` (``y < 0``); moving ``lo == hi`` together gets the sum.
    """
    fl, fu = jnp.isfinite(lo), jnp.isfinite(hi)
    Gx = G @ x
    su = jnp.where(fu, hi - Gx, jnp.inf)
    sl = jnp.where(fl, Gx - lo, jnp.inf)
    eq = fl & fu & (lo == hi)
    act_hi = (eq & (y >= 0)) | (fu & (jnp.maximum(y, 0.0) > su))
    act_lo = ~act_hi & ((eq & (y < 0)) | (fl & (jnp.maximum(-y, 0.0) > sl)))
    return act_lo, act_hi


def _kkt_tangent(H, G, lo, hi, x, y, dH, dg, dG, dlo, dhi):
    """Tangent ``(dx, dy)`` of a QP solution ``(x, y)`` by the KKT system at its active set."""
    n, mc = x.shape[0], lo.shape[0]
    act_lo, act_hi = active_set(G, lo, hi, x, y)
    act = act_lo | act_hi
    dH = 0.5 * (dH + dH.T)
    db = jnp.where(act_hi, dhi, jnp.where(act_lo, dlo, 0.0))
    r1 = -(dH @ x + dg + dG.T @ y)
    r2 = jnp.where(act, db - dG @ x, 0.0)
    eps = jnp.finfo(x.dtype).eps
    K = jnp.block(
        [
            [H, G.T],
            [jnp.where(act[:, None], G, 0.0), jnp.diag(jnp.where(act, -eps, 1.0))],
        ]
    )
    sol = jnp.linalg.solve(K, jnp.concatenate([r1, r2]))
    return sol[:n], sol[n : n + mc]


@_solve.defjvp
def _solve_jvp(iters, tol, warm_x, warm_y, ident, guess, primals, tangents):
    H, g, G, lo, hi, xw, yw, xg = primals
    dH, dg, dG, dlo, dhi, _, _, _ = tangents
    x, y, stats = _solve(H, g, G, lo, hi, xw, yw, xg, iters, tol, warm_x, warm_y, ident, guess)
    dx, dy = _kkt_tangent(H, G, lo, hi, x, y, dH, dg, dG, dlo, dhi)
    return (x, y, stats), (dx, dy, jnp.zeros_like(stats))
