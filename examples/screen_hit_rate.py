"""Hit rate of the PID stability screens (tuning.screen) on the two-link arm.

For a family of PD gains it runs the nonlinear closed loop of the robot-arm study (RK4 arm, 8 s,
robot_arm.yaml's reference, torque disturbance and measurement noise, one sample of io delay),
without and with the actuator rate limit, and compares with the screens on the frozen
linearisation (the ZOH model with its through term exposed, d = 1):

- ``delay-free``: paper §6.2's screen (delay 0, nominal point q = 0);
- ``strict``: delay k = io_delay + d = 2, points q2 in {-40, -20, 0, 20} deg (the reference's
  range), damping floor; ``strict_rate``: plus the describing-function test of the rate limit;
- ``delay_free_rate``: the strict screen at delay 0 (the loop a Smith predictor that is told the
  clipped input sees: the PID, the rate limiter and the delay-free plant), for the NPGMV rows.

Ground truth per rollout: ``bounded`` (not flagged diverged by the loop: |q| <= 2 pi, |tau| <=
1e4) and ``good`` (bounded and the RMS error of both joints below the reference's own RMS, i.e.
better than not moving). Optionally (``--npgmv 0`` or ``40``) also the PID-derived NPGMV of every
PD (tuning.pid.pid_start_weights; beta = 1, absolute form, delay 2, Kalman filter, N = 40 with
the profile [[1,5],[4,9]]), unlimited or (``--npgmv-rate``) with the rate limit at the plant
input, against the screens (the delay-free one is §6.2's claim for the NPGMV).

    python examples/screen_hit_rate.py --set grid          # 10 x 10 kp x kd grid (joint 2 = /2)
    python examples/screen_hit_rate.py --set random        # 100 random per-joint gains (seed 1)
    python examples/screen_hit_rate.py --set grid --npgmv 0 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from npgmv_jax import make_npgmv  # noqa: E402
from npgmv_jax.baselines import make_pid  # noqa: E402
from npgmv_jax.closed_loop import ClosedLoop, sim_params  # noqa: E402
from npgmv_jax.plants.arm import arm_model, arm_nominal, arm_plant  # noqa: E402
from npgmv_jax.transforms import expose_through_term  # noqa: E402
from tuning.pid import PIDGains, apply_weights, frozen_matrices, pid_random, pid_start_weights  # noqa: E402
from tuning.screen import hit_rate, screen_delay_free, screen_strict  # noqa: E402

TS, STEPS, IO_DELAY, RATE = 0.01, 800, 1, 15.0
WAYPOINTS = (
    [[0.0, 0.0], [0.5, 30.0], [3.0, -20.0], [5.5, 10.0]],
    [[0.0, 0.0], [1.0, -40.0], [3.5, 20.0], [6.0, 0.0]],
)


def reference(n_rows: int) -> np.ndarray:
    """robot_arm.yaml's reference (rad): waypoint steps, first-order smoothed (0.2 s)."""
    t = np.arange(n_rows) * TS
    raw = np.zeros((n_rows, 2))
    for j, pts in enumerate(WAYPOINTS):
        ts, vs = np.array([p[0] for p in pts]), np.radians([p[1] for p in pts])
        raw[:, j] = vs[np.searchsorted(ts, t, side="right") - 1]
    out, a = np.zeros_like(raw), math.exp(-TS / 0.2)
    for i in range(1, n_rows):
        out[i] = a * out[i - 1] + (1 - a) * raw[i]
    return out


def gains_set(name: str) -> PIDGains:
    if name == "grid":
        kp, kd = np.meshgrid(np.geomspace(20, 3000, 10), np.geomspace(0.5, 150, 10), indexing="ij")
        kp, kd = kp.ravel(), kd.ravel()
        kp2, kd2 = np.stack([kp, kp / 2], 1), np.stack([kd, kd / 2], 1)
        return PIDGains(kp2, np.zeros_like(kp2), kd2, np.zeros_like(kp2))
    return pid_random(1, 100, 2, kp=(20.0, 2000.0), kd=(0.5, 100.0), per_channel=True)


def loop(ctrl):
    return ClosedLoop(
        arm_plant(), ctrl, TS, STEPS, substeps=4, io_delay=IO_DELAY,
        x_bound=(6.283, 6.283, 1e4, 1e4), u_bound=1e4,
    )  # fmt: skip


def simulate_pd(G: PIDGains, rate: float, ref, key):
    pd = make_pid(TS, 2)
    P = pd.make_params(kp=np.zeros(2))
    P = P._replace(
        kp=jnp.asarray(G.kp), kd=jnp.asarray(G.kd), ki=jnp.asarray(G.ki), tf=jnp.asarray(G.tf)
    )
    sim = sim_params(
        arm_plant(), arm_nominal(), w_std=np.array([5.0, 2.0]), w_pole=0.9,
        v_std=np.radians(0.05), du_max=rate,
    )  # fmt: skip
    f = jax.jit(jax.vmap(loop(pd).rollout, in_axes=(None, 0, None, None)))
    return f(sim, P, ref, key).metrics


def simulate_npgmv(G: PIDGains, horizon: int, ref, key, model, theta, rate=np.inf):
    profile = ((1, 5), (4, 9)) if horizon == 40 else None
    ctrl = make_npgmv(model, horizon=horizon, delay=IO_DELAY + 1, beta=1, profile=profile)
    base = ctrl.make_params(theta, Rf=np.radians(0.05) ** 2, q_std=np.array([5.0, 2.0]))
    ws = []
    for i in range(G.kp.shape[0]):
        g = PIDGains(*(np.asarray(x)[i] for x in G))
        ws.append(
            pid_start_weights(model, theta, g, Ts=TS, beta=1, horizon=horizon, profile=profile)
        )
    W = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *ws)
    sim = sim_params(
        arm_plant(), theta, w_std=np.array([5.0, 2.0]), w_pole=0.9, v_std=np.radians(0.05),
        du_max=rate,
    )  # fmt: skip
    run = jax.jit(jax.vmap(lambda w: loop(ctrl).rollout(sim, apply_weights(base, w), ref, key)))
    return run(W).metrics


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", choices=("grid", "random"), default="grid")
    ap.add_argument("--npgmv", type=int, choices=(0, 40), default=None)
    ap.add_argument("--npgmv-rate", action="store_true", help="NPGMV with the rate limit")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    theta = arm_nominal()
    G = gains_set(args.set)
    ref_np = reference(STEPS + 60)
    ref = jnp.asarray(ref_np)
    rms_ref = np.degrees(np.sqrt(np.mean(ref_np[:STEPS] ** 2, axis=0)))
    key = jax.random.fold_in(jax.random.split(jax.random.PRNGKey(0))[1], 0)  # the study's
    model = expose_through_term(arm_model(TS, "zoh"), 1, theta)
    pts = [
        frozen_matrices(model, theta, x0=np.array([0.0, math.radians(q2), 0.0, 0.0]))
        for q2 in (0.0, -40.0, -20.0, 20.0)
    ]
    t0 = time.perf_counter()
    s_free = screen_delay_free(pts[0], G, TS)
    s_strict = screen_strict(pts, G, TS, delay=IO_DELAY + 1)
    s_rate = screen_strict(
        pts, G, TS, delay=IO_DELAY + 1, rate_limit=RATE, reference=ref_np[:STEPS]
    )
    s_free_rate = screen_strict(pts, G, TS, delay=0, rate_limit=RATE, reference=ref_np[:STEPS])
    t_screen = time.perf_counter() - t0
    report = {"set": args.set, "n": int(G.kp.shape[0]), "screen_seconds": t_screen, "rows": {}}
    per = report["per_candidate"] = {
        "kp": G.kp.tolist(), "kd": G.kd.tolist(),
        "keep": {
            n: s.keep.tolist()
            for n, s in (("delay_free", s_free), ("strict", s_strict), ("strict_rate", s_rate),
                         ("delay_free_rate", s_free_rate))
        },
    }  # fmt: skip
    for label, rate in (("unlimited", np.inf), ("rate_limited", RATE)):
        t0 = time.perf_counter()
        met = simulate_pd(G, rate, ref, key)
        bounded = ~np.asarray(met.diverged)
        good = bounded & np.all(np.degrees(np.asarray(met.rms_error)) < rms_ref, axis=1)
        screens = {"delay_free": s_free, "strict": s_strict}
        if rate < np.inf:
            screens["strict_rate"] = s_rate
        for sname, scr in screens.items():
            for truth, tv in (("bounded", bounded), ("good", good)):
                report["rows"][f"pd {label} | {sname} vs {truth}"] = hit_rate(scr.keep, tv)
        per[f"pd_{label}_bounded"], per[f"pd_{label}_good"] = bounded.tolist(), good.tolist()
        report[f"pd_{label}_counts"] = {
            "bounded": int(bounded.sum()), "good": int(good.sum()),
            "seconds": time.perf_counter() - t0,
        }  # fmt: skip
    if args.npgmv is not None:
        t0 = time.perf_counter()
        rate = RATE if args.npgmv_rate else np.inf
        met = simulate_npgmv(G, args.npgmv, ref, key, model, theta, rate)
        bounded = ~np.asarray(met.diverged)
        good = bounded & np.all(np.degrees(np.asarray(met.rms_error)) < rms_ref, axis=1)
        tag = f"npgmv N={args.npgmv}" + (" rate_limited" if args.npgmv_rate else "")
        scr_list = [("delay_free", s_free), ("strict", s_strict)]
        if args.npgmv_rate:
            scr_list += [("strict_rate", s_rate), ("delay_free_rate", s_free_rate)]
        for sname, scr in scr_list:
            for truth, tv in (("bounded", bounded), ("good", good)):
                report["rows"][f"{tag} | {sname} vs {truth}"] = hit_rate(scr.keep, tv)
        per["npgmv_bounded"], per["npgmv_good"] = bounded.tolist(), good.tolist()
        report["npgmv_counts"] = {
            "bounded": int(bounded.sum()), "good": int(good.sum()),
            "mean_clip_fraction": float(np.mean(np.asarray(met.clip_fraction))),
            "seconds": time.perf_counter() - t0,
        }  # fmt: skip
    print(f"{args.set}: {report['n']} PD gain pairs, screens {t_screen:.1f} s")
    for k, v in report.items():
        if k.endswith("counts"):
            print(f"  {k}: {v}")
    print(f"  {'':44s} kept&ok kept&bad drop&ok drop&bad  hit  prec  recall")
    for name, h in report["rows"].items():
        print(
            f"  {name:44s} {h['kept_bounded']:7d} {h['kept_diverged']:8d} {h['dropped_bounded']:7d} "
            f"{h['dropped_diverged']:8d} {h['hit_rate']:5.2f} {h['precision']:5.2f} {h['recall']:5.2f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    return report


if __name__ == "__main__":
    main()
