"""Quick start: NPGMV on a small nonlinear (state-dependent) plant, in your own loop.

Run: python examples/quickstart.py
"""

import jax
import jax.numpy as jnp
import numpy as np

import npgmv_jax as npg


# 1. A state-dependent model: x0(t+1) = A0(x0) x0 + B0 u0(t-k),  y = C0 x0
def matrices(x0, u0_delayed, p, theta):
    stiff = theta["k"] * (1.0 + 0.5 * x0[0] ** 2)  # hardening spring
    A0 = jnp.array([[1.0, 0.1], [-0.1 * stiff, 0.9]])
    B0 = jnp.array([[0.0], [0.1]])
    C0 = jnp.array([[1.0, 0.0]])
    E0 = jnp.zeros((1, 1))
    return npg.SDMatrices(A0, B0, C0, E0, C0m=C0, E0m=E0, D0=B0)


model = npg.StateDependentModel(n0=2, m=1, r=1, rm=1, nw0=1, matrices=matrices)

# 2. A controller: static options are closed over by the factory
ctrl = npg.make_npgmv(model, horizon=10, delay=2, beta=1, profile=[[1, 4], [7, 1]])

# 3. Traced parameters: plant theta and all weightings (vmap / grad over any leaf)
params = ctrl.make_params(
    {"k": 1.0},
    Pc=npg.error_weighting_tf([1.0, -0.5], [1.0, -1.0], r=1),  # integral action on e = r - y
    Fc=npg.control_weighting_static(0.0, m=1),
    lam=0.3,  # weight of each move Δu
    Rf=1e-4,  # measurement-noise variance
    q_std=0.01,  # process-noise std
)
state = ctrl.init(params)
step = jax.jit(ctrl.step)

# 4. Your loop: true plant with the same structure and a 2-sample transport delay
x, u_hist = np.zeros(2), [np.zeros(1)] * 2
r_preview = jnp.ones((ctrl.preview_length, 1))  # r(t .. t+k+N): a unit step
rng = np.random.default_rng(0)
for _ in range(80):
    zm = x[:1] + 1e-2 * rng.standard_normal(1)
    u, state, diag = step(params, state, zm, r_preview)
    u_hist.append(np.asarray(u))
    mats = matrices(x, u_hist[0], None, {"k": 1.0})
    x = np.asarray(mats.A0 @ x + mats.B0 @ u_hist.pop(0))
print(f"y(80) = {x[0]:.4f} (reference 1.0), residual {float(diag.residual):.1e}")
