"""Plain NumPy NPGMV on the two-link arm: the independent reference of the benchmark.

Written the way a careful user would write it without JAX: every per-sample computation is
vectorised with NumPy/SciPy (matrix products, ``scipy.linalg.expm``, LAPACK solves), while the
loops over time and over Monte-Carlo samples are plain Python. Nothing here imports the engine
(``npgmv_jax``): the arm dynamics, the ZOH model, the augmented system, the reduced Kalman filter,
the prediction and the special-form NPGMV solve are restated from docs/algorithm.md (§2-§6, §12).

The case covered is the benchmark's: ``beta = 1`` (incremental), ``W1 = I``, a static error
weighting ``Pc = Ep`` (no filter state), a constant control weighting ``Fc = F0``, move weights
``lam``, delay ``k >= 1``, ``scheduling = "previous"``, a move every sample (``T_u = I``), the
reduced filter on ``[x0; xd]`` and an LTI output-disturbance model with ``nd >= 0`` states.

Augmented state ``x = [x0 (4); xd (nd); xi (2)]`` (the engine's order with ``np = 0``)::

    A = [[A0, 0, B0], [0, Ad, 0], [0, 0, I]]     B = [B0; 0; I]     D = [[q B0, 0], [0, Dd], [0, 0]]
    C = Cm = [[I 0], Cd, 0]                      (y = ym = q, no through term)
    ep = Ep (r - C x)                            (dp = Ep r, Cpa = -Ep C, Epa = 0)

Per step at time t (``zm`` observed, ``r(t .. t+k+N)`` previewed):

1. measurement update (Joseph form, Cholesky of the innovation covariance);
2. k-step prediction with the buffered past increments ``du0(t-k) .. du0(t-1)``;
3. horizon prediction along the previous plan shifted by one sample: free response ``Dt`` and the
   block lower-triangular ``Y_P`` by the forward-sensitivity recursion ``X <- A X + B e_i``;
4. ``(Y_P' Y_P + I (x) F0 + diag(lam^2)) V = -Y_P' Dt`` by LU; apply ``u = u(t-1) + V[0]``;
5. time update of the filter with the matrices at ``xhat(t|t)``.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla


def limit_blas_threads(n: int = 1) -> list[str]:
    """Set the thread count of every OpenBLAS loaded in this process (NumPy's and SciPy's).

    The matrices here are at most ((N+1) m)^2: a threaded BLAS only adds synchronisation (and, on a
    loaded machine, spinning threads), so a careful NumPy user runs these loops single-threaded
    (what ``threadpoolctl`` or ``OPENBLAS_NUM_THREADS=1`` does). Best effort: returns the libraries
    it set, an empty list when none was found.
    """
    done = []
    try:
        with open("/proc/self/maps") as f:
            paths = (line.split()[-1] for line in f if len(line.split()) >= 6)
            libs = sorted(
                {
                    p
                    for p in paths
                    if "openblas" in p.rsplit("/", 1)[-1].lower() and ".so" in p.rsplit("/", 1)[-1]
                }
            )
    except OSError:
        return done
    names = (
        "scipy_openblas_set_num_threads64_",
        "scipy_openblas_set_num_threads",
        "openblas_set_num_threads64_",
        "openblas_set_num_threads",
    )
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in names:
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                done.append(f"{path}:{name}")
                break
    return done


# ---------------------------------------------------------------------------------------------
# Arm dynamics (docs/algorithm.md §12)
# ---------------------------------------------------------------------------------------------


def arm_coefficients(th: dict):
    """``(a1, a2, a3, a4)`` from the physical parameters (a dict of floats)."""
    a1 = (
        th["I1"]
        + th["m1"] * th["lc1"] ** 2
        + th["Ie"]
        + th["me"] * th["lce"] ** 2
        + th["me"] * th["l1"] ** 2
    )
    a2 = th["Ie"] + th["me"] * th["lce"] ** 2
    a3 = th["me"] * th["l1"] * th["lce"] * np.cos(th["de"])
    a4 = th["me"] * th["l1"] * th["lce"] * np.sin(th["de"])
    return a1, a2, a3, a4


def arm_HC(x, th: dict, coef=None):
    """Inertia ``H(q)`` (2, 2) and Coriolis-plus-friction ``C(q, q')`` (2, 2) at ``x`` (4,)."""
    a1, a2, a3, a4 = arm_coefficients(th) if coef is None else coef
    c2, s2 = np.cos(x[1]), np.sin(x[1])
    h12 = a2 + a3 * c2 + a4 * s2
    H = np.array([[a1 + 2 * a3 * c2 + 2 * a4 * s2, h12], [h12, a2]])
    h = a3 * s2 - a4 * c2
    C = np.array([[-h * x[3] + th["d1"], -h * (x[2] + x[3])], [h * x[2], th["d2"]]])
    return H, C


def inv2(M):
    """Closed-form inverse of a (2, 2) matrix."""
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    return np.array([[M[1, 1], -M[0, 1]], [-M[1, 0], M[0, 0]]]) / det


def arm_rhs(x, tau, w, th: dict, coef=None):
    """``x' = [q'; H^-1 (tau + w - C q')]`` for ``x = [q, q']`` (4,)."""
    H, C = arm_HC(x, th, coef)
    qdd = inv2(H) @ (tau + w - C @ x[2:])
    return np.concatenate([x[2:], qdd])


def rk4(x, u, w, th: dict, Ts: float, substeps: int, coef=None):
    """One sample ``Ts`` of the true arm by classical RK4 with ``substeps`` sub-steps (ZOH)."""
    h = Ts / substeps
    for _ in range(substeps):
        k1 = arm_rhs(x, u, w, th, coef)
        k2 = arm_rhs(x + 0.5 * h * k1, u, w, th, coef)
        k3 = arm_rhs(x + 0.5 * h * k2, u, w, th, coef)
        k4 = arm_rhs(x + h * k3, u, w, th, coef)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def arm_zoh(x0, th: dict, Ts: float, coef=None):
    """ZOH discretisation of the frozen form (96) at ``x0``: ``(A0 (4,4), B0 (4,2))``.

    ``expm([[Ac, Bc], [0, 0]] Ts)`` with ``Ac = [[0, I], [0, -H^-1 C]]``, ``Bc = [0; H^-1]``.
    """
    H, C = arm_HC(x0, th, coef)
    Hinv = inv2(H)
    M = np.zeros((6, 6))
    M[0:2, 2:4] = np.eye(2)
    M[2:4, 2:4] = -Hinv @ C
    M[2:4, 4:6] = Hinv
    E = sla.expm(M * Ts)
    return E[:4, :4], E[:4, 4:]


def phi_2x2(X, degree: int = 10, max_squarings: int = 6):
    """``(exp(X), phi1(X), phi2(X))`` of a (2, 2) ``X``: Horner for ``phi2`` at ``X / 2^s``, then
    ``s`` doublings (the algorithm of ``npgmv_jax.plants.arm.phi_functions_2x2``, in NumPy)."""
    norm = np.max(np.sum(np.abs(X), axis=0))
    if not norm <= 0.25 * 2.0**max_squarings:
        nan = np.full((2, 2), np.nan)
        return nan, nan, nan
    s = int(np.clip(np.ceil(np.log2(max(norm, 1e-300) / 0.25)), 0, max_squarings))
    Xs = X * 0.5**s
    eye = np.eye(2)
    fact = [1.0 / math.factorial(j + 2) for j in range(degree + 1)]
    p2 = fact[degree] * eye
    for j in range(degree - 1, -1, -1):
        p2 = Xs @ p2 + fact[j] * eye
    p1 = eye + Xs @ p2
    E = eye + Xs @ p1
    for _ in range(s):
        p2, p1, E = 0.5 * p2 + 0.25 * (p1 @ p1), 0.5 * (p1 @ (E + eye)), E @ E
    return E, p1, p2


def arm_zoh_structured(x0, th: dict, Ts: float, coef=None):
    """The same ZOH pair as :func:`arm_zoh` from the 2x2 blocks (``X = -Ts H^-1 C``):
    ``A0 = [[I, Ts phi1], [0, exp(X)]]``, ``B0 = [[Ts^2 phi2 H^-1]; [Ts phi1 H^-1]]``."""
    H, C = arm_HC(x0, th, coef)
    Hinv = inv2(H)
    E, p1, p2 = phi_2x2(-Ts * (Hinv @ C))
    A0 = np.zeros((4, 4))
    A0[:2, :2] = np.eye(2)
    A0[:2, 2:] = Ts * p1
    A0[2:, 2:] = E
    B0 = np.vstack([Ts * Ts * (p2 @ Hinv), Ts * (p1 @ Hinv)])
    return A0, B0


# ---------------------------------------------------------------------------------------------
# Controller
# ---------------------------------------------------------------------------------------------


@dataclass
class NumpyNPGMV:
    """NPGMV (special form, beta = 1) with a reduced Kalman filter, in NumPy.

    Attributes:
      theta: arm parameters of the controller's model (dict of floats).
      Ts, N, k: sample time, horizon, delay (k >= 1).
      Ep: (2, 2) static error weighting; F0: (2, 2) constant control weighting;
      lam: (N+1, 2) move weights; Rf: (2, 2); q_std: (2,) process-noise std on ``D0 = B0``.
      Ad, Dd, Cd, Cdm: output-disturbance model (``nd`` may be 0).
    """

    theta: dict
    Ts: float
    N: int
    k: int
    Ep: np.ndarray
    F0: np.ndarray
    lam: np.ndarray
    Rf: np.ndarray
    q_std: np.ndarray
    Ad: np.ndarray
    Dd: np.ndarray
    Cd: np.ndarray
    Cdm: np.ndarray
    zoh: str = "structured"  # "structured" (2x2 phi functions, as the JAX model) | "expm" (scipy)
    solver: str = "cholesky"  # "cholesky" (symmetric F0, as the benchmark's JAX controller) | "lu"

    def __post_init__(self):
        if self.zoh not in ("structured", "expm"):
            raise ValueError(f"zoh: expected 'structured' or 'expm', got {self.zoh!r}")
        if self.solver not in ("cholesky", "lu"):
            raise ValueError(f"solver: expected 'cholesky' or 'lu', got {self.solver!r}")
        self._zoh = arm_zoh_structured if self.zoh == "structured" else arm_zoh
        if self.k < 1:
            raise ValueError(f"k: expected >= 1, got {self.k}")
        self.m = 2
        self.n0 = 4
        self.nd = self.Ad.shape[0]
        self.n = self.n0 + self.nd + self.m
        self.nf = self.n0 + self.nd
        self.N1 = self.N + 1
        self.coef = arm_coefficients(self.theta)
        C0 = np.hstack([np.eye(2), np.zeros((2, 2))])
        self.C = np.hstack([C0, self.Cd, np.zeros((2, self.m))])  # (r, n)
        self.Cm = np.hstack([C0, self.Cdm, np.zeros((2, self.m))])  # (rm, n)
        self.Cpa = -self.Ep @ self.C
        nV = self.N1 * self.m
        self.M_const = np.kron(np.eye(self.N1), self.F0) + np.diag(self.lam.reshape(-1) ** 2)
        assert self.M_const.shape == (nV, nV)

    # -- augmented matrices at a state -------------------------------------------------------
    def aug(self, x):
        """``(A (n,n), B (n,m), Df (nf, nw))`` at augmented state ``x`` (matrices depend on x0)."""
        n0, nd, m, n = self.n0, self.nd, self.m, self.n
        A0, B0 = self._zoh(x[:n0], self.theta, self.Ts, self.coef)
        A = np.zeros((n, n))
        A[:n0, :n0] = A0
        A[:n0, n0 + nd :] = B0
        A[n0 : n0 + nd, n0 : n0 + nd] = self.Ad
        A[n0 + nd :, n0 + nd :] = np.eye(m)
        B = np.zeros((n, m))
        B[:n0] = B0
        B[n0 + nd :] = np.eye(m)
        nw = self.Dd.shape[1]
        Df = np.zeros((self.nf, m + nw))
        Df[:n0, :m] = B0 * self.q_std[None, :]
        Df[n0:, m:] = self.Dd
        return A, B, Df

    def init(self, x0_hat=None, P0=None):
        """Initial state: ``xhat(0|-1) = [x0_hat; 0; 0]``, ``P = P0`` (default identity)."""
        xhat = np.zeros(self.n)
        if x0_hat is not None:
            xhat[: self.nf] = x0_hat
        P = np.eye(self.nf) if P0 is None else np.array(P0, float)
        return dict(
            xhat=xhat,
            P=P,
            buf=np.zeros((self.k, self.m)),
            u_prev=np.zeros(self.m),
            plan=np.zeros((self.N1, self.m)),
        )

    def step(self, s: dict, zm, r_prev):
        """One control step. ``r_prev``: (k+N+1, 2) ``r(t .. t+k+N)``. Returns ``(u, state)``."""
        nf, k, m, N1 = self.nf, self.k, self.m, self.N1
        xhat, P, buf = s["xhat"], s["P"], s["buf"]
        # 1. measurement update (Joseph form); Cm does not depend on the state here
        Cf = self.Cm[:, :nf]
        innov = zm - self.Cm @ xhat
        PCt = P @ Cf.T
        S = Cf @ PCt + self.Rf
        S = 0.5 * (S + S.T)
        K = sla.cho_solve(sla.cho_factor(S), PCt.T).T
        x_tt = xhat.copy()
        x_tt[:nf] += K @ innov
        IKC = np.eye(nf) - K @ Cf
        P_tt = IKC @ P @ IKC.T + K @ self.Rf @ K.T
        P_tt = 0.5 * (P_tt + P_tt.T)
        # 2. k-step prediction (first matrices shared with the time update)
        A_t, B_t, Df_t = self.aug(x_tt)
        x = A_t @ x_tt + B_t @ buf[0]
        for j in range(1, k):
            A, B, _ = self.aug(x)
            x = A @ x + B @ buf[j]
        # 3. horizon: scheduling trajectory from the shifted previous plan
        plan = np.vstack([s["plan"][1:], s["plan"][-1:]])
        r_h = r_prev[k:]
        Dt = np.empty((N1, 2))
        YP = np.zeros((N1 * 2, N1 * m))
        X = np.zeros((self.n, N1 * m))
        xb, xf = x, x.copy()
        for i in range(N1):
            A, B, _ = self.aug(xb)
            Dt[i] = self.Ep @ r_h[i] + self.Cpa @ xf
            cols = (i + 1) * m  # only the first i+1 column blocks are non-zero
            YP[2 * i : 2 * i + 2, :cols] = self.Cpa @ X[:, :cols]
            xb = A @ xb + B @ plan[i]
            xf = A @ xf
            X[:, :cols] = A @ X[:, :cols]
            X[:, i * m : cols] += B
        # 4. special-form solve (Cholesky: M is symmetric positive definite for this F0; or LU)
        Mmat = YP.T @ YP + self.M_const
        b = YP.T @ Dt.reshape(-1)
        if self.solver == "cholesky":
            V = -sla.cho_solve(sla.cho_factor(Mmat, lower=True, check_finite=False), b)
        else:
            V = -np.linalg.solve(Mmat, b)
        dU = V.reshape(N1, m)
        u = s["u_prev"] + dU[0]
        # 5. filter time update
        Af = A_t[:nf, :nf]
        xhat_n = A_t @ x_tt + B_t @ buf[0]
        P_n = Af @ P_tt @ Af.T + Df_t @ Df_t.T
        buf_n = np.vstack([buf[1:], dU[:1]])
        return u, dict(xhat=xhat_n, P=0.5 * (P_n + P_n.T), buf=buf_n, u_prev=u, plan=dU)


# ---------------------------------------------------------------------------------------------
# Closed loop
# ---------------------------------------------------------------------------------------------


def rollout(
    ctrl: NumpyNPGMV,
    theta_true: dict,
    x_init,
    ref,
    steps: int,
    Ts: float,
    substeps: int,
    v_std=0.0,
    v_noise=None,
    w_std=0.0,
    w_pole=0.0,
    xi_noise=None,
    w0=None,
):
    """Closed loop of the true arm (RK4) and ``ctrl`` over ``steps`` samples.

    Args:
      ref: (>= steps + k + N + 1, 2) reference from t = 0 (the last row is repeated past the end).
      v_noise: (steps, 2) standard-normal measurement noise (scaled by ``v_std``); None: zero.
      xi_noise: (steps, 2) standard-normal innovations of the AR(1) torque disturbance
        ``w(t+1) = a w(t) + sqrt(1 - a^2) w_std xi(t)``; ``w0`` its initial value.

    Returns:
      dict of ``y`` (steps, 2), ``u`` (steps, 2), ``x`` (steps, 4) at each t, and ``metrics``
      (RMS tracking error and control std over the run).
    """
    L = ctrl.k + ctrl.N + 1
    ref = np.asarray(ref, float)
    coef = arm_coefficients(theta_true)
    x = np.asarray(x_init, float).copy()
    w = np.zeros(2) if w0 is None else np.asarray(w0, float)
    s = ctrl.init()
    ys, us, xs = np.empty((steps, 2)), np.empty((steps, 2)), np.empty((steps, 4))
    T = ref.shape[0]
    for t in range(steps):
        y = x[:2]
        zm = y + (v_std * v_noise[t] if v_noise is not None else 0.0)
        idx = np.minimum(t + np.arange(L), T - 1)
        u, s = ctrl.step(s, zm, ref[idx])
        xs[t], ys[t], us[t] = x, y, u
        x = rk4(x, u, w, theta_true, Ts, substeps, coef)
        if xi_noise is not None:
            w = w_pole * w + np.sqrt(1 - w_pole**2) * w_std * xi_noise[t]
    e = ref[:steps] - ys
    metrics = dict(rms_error=np.sqrt(np.mean(e**2, axis=0)), u_std=np.std(us, axis=0))
    return dict(y=ys, u=us, x=xs, metrics=metrics)


def rollout_batch(
    ctrl: NumpyNPGMV, thetas: list, x_init, ref, steps: int, Ts: float, substeps: int
) -> list:
    """Monte-Carlo loop over samples (plain Python): one controller (its model fixed), one true
    plant per entry of ``thetas``; returns the list of per-sample :func:`rollout` results."""
    return [rollout(ctrl, th, x_init, ref, steps, Ts, substeps) for th in thetas]


def from_scenario(
    sc, theta: dict, zoh: str = "structured", solver: str | None = None
) -> NumpyNPGMV:
    """The NumPy controller of a :class:`benchmarks.scenario.Scenario` for model parameters
    ``theta`` (``solver`` default: the scenario's, ``"cholesky"`` or ``"lu"`` for ``"special"``)."""
    from .scenario import disturbance_np

    Ad, Dd, Cd, Cdm = disturbance_np(sc)
    return NumpyNPGMV(
        theta=theta,
        Ts=sc.Ts,
        N=sc.N,
        k=sc.k,
        Ep=np.eye(2),
        F0=sc.f0 * np.eye(2),
        lam=np.full((sc.N + 1, 2), sc.lam),
        Rf=sc.rf * np.eye(2),
        q_std=np.full(2, sc.q_std),
        Ad=Ad,
        Dd=Dd,
        Cd=Cd,
        Cdm=Cdm,
        zoh=zoh,
        solver=solver or ("lu" if sc.solver == "special" else "cholesky"),
    )
