"""Figures of the studies (matplotlib, Agg canvas, no pyplot global state).

Every function takes plain NumPy arrays (anything ``np.asarray`` accepts), draws one figure and
writes it atomically to ``path`` (format from the suffix, PNG when there is none); ``formats``
writes extra copies with the same stem (``formats=("png", "pdf")``). Each returns the list of
files written. One colour per controller, the same in every figure (:func:`controller_colors`).
Non-finite values (diverged samples) are dropped from statistics and counted in the figure.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from experiments.io import atomic_write

__all__ = [
    "auto_zoom_window",
    "controller_colors",
    "pareto_front",
    "plot_mc_boxplots",
    "plot_pareto",
    "plot_ranking",
    "plot_refinement",
    "plot_sweep",
    "plot_tracking",
    "plot_zoom",
    "save_figure",
]

_KNOWN = {"pd": "tab:blue", "npgmv": "tab:orange", "npgmv_constrained": "tab:green"}
_STYLES = ["-", "--", "-.", ":"]
_CYCLE = ["tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray"]


def controller_colors(names: Sequence[str]) -> dict[str, str]:
    """A stable colour per controller: pd blue, npgmv orange, npgmv_constrained green."""
    out, k = {}, 0
    for name in names:
        if name in _KNOWN:
            out[name] = _KNOWN[name]
        else:
            out[name] = _CYCLE[k % len(_CYCLE)]
            k += 1
    return out


def save_figure(
    fig: Figure, path: str | Path, formats: Sequence[str] | None = None, dpi: int = 150
) -> list[Path]:
    """Render ``fig`` and write it atomically to ``path`` (and ``path`` with each extra format)."""
    path = Path(path)
    if not path.suffix:
        path = path.with_suffix(".png")
    targets = [path] + [path.with_suffix("." + f.lstrip(".")) for f in (formats or ())]
    written = []
    FigureCanvasAgg(fig)
    for target in dict.fromkeys(targets):
        buf = io.BytesIO()
        fig.savefig(buf, format=target.suffix.lstrip("."), dpi=dpi)
        written.append(atomic_write(target, buf.getvalue()))
    return written


def _as2d(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a (T,) or (T, m) array, got shape {a.shape}")
    return a


def _wants_log(values, log: bool | None) -> bool:
    """``log`` if given, else True when the finite values are positive and span > 100x."""
    if log is not None:
        return bool(log)
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    return bool(v.size and v.min() > 0 and v.max() / v.min() > 100)


def _figure(nrows: int, ncols: int, width: float, height: float, **kw):
    fig = Figure(figsize=(width, height), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def plot_tracking(
    t,
    q_ref,
    q_by_ctrl: Mapping[str, object],
    tau_by_ctrl: Mapping[str, object],
    path: str | Path,
    *,
    joint_names: Sequence[str] | None = None,
    angle_unit: str = "deg",
    torque_unit: str = "N m",
    output_labels: Sequence[str] | None = None,
    input_labels: Sequence[str] | None = None,
    title: str | None = None,
    formats: Sequence[str] | None = None,
    dpi: int = 150,
    diverged_at: Mapping[str, int] | None = None,
) -> list[Path]:
    """Outputs against the reference (top row) and inputs (bottom row), per channel (Fig. 6).

    ``output_labels`` / ``input_labels`` (e.g. ``"q1 [deg]"``) name the axes; by default the arm's
    ``q1 [deg]``, ``tau1 [N m]``. Every panel has a legend; controllers differ by colour and line
    style. A controller in ``diverged_at`` (controller -> first step of divergence, -1: none) is
    drawn up to that step only (the frozen values after it are not a trajectory), ends in a cross,
    and its legend entry says when it diverged.

    Args:
      t: (T,) times [s].
      q_ref: (T, m) reference angles (in ``angle_unit``).
      q_by_ctrl: controller -> (T, m) angles.
      tau_by_ctrl: controller -> (T, m) torques.
    """
    t = np.asarray(t, dtype=float)
    ref = _as2d(q_ref, "q_ref")
    m = ref.shape[1]
    names = joint_names or [f"joint {j + 1}" for j in range(m)]
    colors = controller_colors(list(dict.fromkeys([*q_by_ctrl, *tau_by_ctrl])))
    cut = {n: int(k) for n, k in (diverged_at or {}).items() if int(k) >= 0}

    def line(ax, i, name, x, lw):
        k = cut.get(name, len(t))
        label = name if name not in cut else f"{name} (diverged at {t[min(k, len(t) - 1)]:.2f} s)"
        ax.plot(t[:k], x[:k], color=colors[name], ls=_STYLES[i % len(_STYLES)], lw=lw, label=label)
        if name in cut and k > 0:
            ax.plot(t[k - 1], x[k - 1], "x", color=colors[name], ms=8, mew=2)

    fig, axes = _figure(2, m, 5.0 * m, 6.0, sharex=True)
    for j in range(m):
        ax = axes[0, j]
        ax.plot(t, ref[:, j], "k--", lw=1.2, label="reference", zorder=5)
        for i, (name, q) in enumerate(q_by_ctrl.items()):
            line(ax, i, name, _as2d(q, f"q_by_ctrl[{name!r}]")[:, j], 1.0)
        ax.set_ylabel(output_labels[j] if output_labels else f"q{j + 1} [{angle_unit}]")
        ax.set_title(names[j])
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="x-small")
        ax = axes[1, j]
        for i, (name, tau) in enumerate(tau_by_ctrl.items()):
            line(ax, i, name, _as2d(tau, f"tau_by_ctrl[{name!r}]")[:, j], 0.8)
        ax.set_ylabel(input_labels[j] if input_labels else f"tau{j + 1} [{torque_unit}]")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="x-small")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, formats, dpi)


def auto_zoom_window(
    t, tau_by_ctrl: Mapping[str, object], width: float | None = None
) -> tuple[float, float]:
    """The window of length ``width`` (default 10 % of the span) where the torques change most.

    Scores each sample by the largest ``sum_j |Δtau_j|`` over controllers and takes the window
    with the largest total score.
    """
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        return (float(t[0]), float(t[0])) if t.size else (0.0, 0.0)
    span = float(t[-1] - t[0])
    width = 0.1 * span if width is None else float(width)
    if width >= span or not tau_by_ctrl:
        return float(t[0]), float(t[-1])
    score = np.zeros(t.size)
    for tau in tau_by_ctrl.values():
        d = np.abs(np.diff(_as2d(tau, "tau"), axis=0)).sum(axis=1)
        d = np.where(np.isfinite(d), d, 0.0)
        score[1:] = np.maximum(score[1:], d)
    dt = span / (t.size - 1)
    n = max(2, int(round(width / dt)))
    sums = np.convolve(score, np.ones(n), mode="valid")
    i0 = int(np.argmax(sums))
    return float(t[i0]), float(t[min(i0 + n - 1, t.size - 1)])


def plot_zoom(
    t,
    tau_by_ctrl: Mapping[str, object],
    window: tuple[float, float] | None,
    path: str | Path,
    *,
    width: float | None = None,
    torque_unit: str = "N m",
    input_labels: Sequence[str] | None = None,
    title: str | None = None,
    formats: Sequence[str] | None = None,
    dpi: int = 150,
) -> list[Path]:
    """Torques over a short window, drawn as held (ZOH) steps, one row per joint (Fig. 7).

    ``window``: ``(t0, t1)``; ``None`` picks :func:`auto_zoom_window` (``width`` seconds).
    """
    t = np.asarray(t, dtype=float)
    t0, t1 = window if window is not None else auto_zoom_window(t, tau_by_ctrl, width)
    sel = (t >= t0) & (t <= t1)
    taus = {k: _as2d(v, f"tau_by_ctrl[{k!r}]") for k, v in tau_by_ctrl.items()}
    m = next(iter(taus.values())).shape[1] if taus else 1
    colors = controller_colors(list(taus))
    fig, axes = _figure(m, 1, 7.0, 2.6 * m, sharex=True)
    for j in range(m):
        ax = axes[j, 0]
        for i, (name, tau) in enumerate(taus.items()):
            ax.step(
                t[sel],
                tau[sel, j],
                where="post",
                color=colors[name],
                ls=_STYLES[i % len(_STYLES)],
                lw=1.0,
                label=name,
            )
        ax.set_ylabel(input_labels[j] if input_labels else f"tau{j + 1} [{torque_unit}]")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="x-small")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title or f"torques, {t0:.2f} s to {t1:.2f} s")
    return save_figure(fig, path, formats, dpi)


def plot_mc_boxplots(
    stats_by_ctrl: Mapping[str, Mapping[str, object]],
    path: str | Path,
    *,
    units: Mapping[str, str] | None = None,
    diverged: Mapping[str, int] | None = None,
    log: bool | None = None,
    title: str | None = None,
    formats: Sequence[str] | None = None,
    dpi: int = 150,
) -> list[Path]:
    """One panel per statistic (e.g. ``RMS err q1 [deg]``), one box per controller over the
    Monte-Carlo samples; under each box the number of samples it holds and the diverged count.

    ``stats_by_ctrl``: controller -> statistic -> (S,) samples. Non-finite samples (diverged) are
    left out of the box and counted; ``diverged`` (controller -> count) gives the counts instead.
    ``log``: a log axis per panel (``None``: where the finite values span more than 30x).
    """
    ctrls = list(stats_by_ctrl)
    stats = list(dict.fromkeys(s for c in ctrls for s in stats_by_ctrl[c]))
    colors = controller_colors(ctrls)
    ncols = min(4, max(1, len(stats)))
    nrows = -(-max(1, len(stats)) // ncols)
    fig, axes = _figure(nrows, ncols, 3.4 * ncols, 3.4 * nrows)
    for k, stat in enumerate(stats):
        ax = axes[k // ncols, k % ncols]
        data, labels, pos, cols = [], [], [], []
        for i, c in enumerate(ctrls):
            x = np.asarray(stats_by_ctrl[c].get(stat, []), dtype=float).ravel()
            finite = x[np.isfinite(x)]
            bad = diverged.get(c, 0) if diverged is not None else x.size - finite.size
            labels.append(f"{c}\nn={finite.size}" + (f", {bad} div." if bad else ""))
            if finite.size:
                data.append(finite)
                pos.append(i + 1)
                cols.append(colors[c])
        if data:
            parts = ax.boxplot(
                data, positions=pos, widths=0.6, patch_artist=True, medianprops={"color": "black"}
            )
            for patch, col in zip(parts["boxes"], cols, strict=True):
                patch.set_facecolor(col)
                patch.set_alpha(0.6)
            all_x = np.concatenate(data)
            if (log if log is not None else _spread(all_x) > 30.0) and np.all(all_x > 0):
                ax.set_yscale("log")
        ax.set_xticks(range(1, len(ctrls) + 1))
        ax.set_xticklabels(labels, rotation=20, fontsize="x-small")
        ax.set_xlim(0.4, len(ctrls) + 0.6)
        unit = (units or {}).get(stat)
        ax.set_title(stat + (f" [{unit}]" if unit else ""), fontsize="medium")
        ax.grid(alpha=0.3, axis="y")
    for k in range(len(stats), nrows * ncols):
        axes[k // ncols, k % ncols].set_visible(False)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, formats, dpi)


def _spread(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x) & (x > 0)]
    return float(x.max() / x.min()) if x.size else 1.0


def plot_ranking(
    scores,
    labels: Sequence[str],
    path: str | Path,
    *,
    errors=None,
    top: int = 20,
    lower_is_better: bool = True,
    xlabel: str = "robust objective",
    title: str | None = None,
    logx: bool | None = None,
    formats: Sequence[str] | None = None,
    dpi: int = 150,
) -> list[Path]:
    """Horizontal bars of the best ``top`` candidates, best on top.

    ``scores``: (C,) objective per candidate; ``errors``: optional (C,) spread drawn as error bars;
    non-finite scores rank last and are counted in the title. ``logx``: log objective axis
    (default: when the shown scores are positive and span more than 100x, e.g. a divergence
    penalty next to ordinary costs).
    """
    s = np.asarray(scores, dtype=float).ravel()
    if len(labels) != s.size:
        raise ValueError(f"labels: expected {s.size} labels (one per score), got {len(labels)}")
    key = np.where(np.isfinite(s), s if lower_is_better else -s, np.inf)
    order = np.argsort(key, kind="stable")[: max(1, top)]
    order = [i for i in order if np.isfinite(s[i])]
    n_bad = int((~np.isfinite(s)).sum())
    fig, axes = _figure(1, 1, 7.0, 0.8 + 0.3 * max(len(order), 1))
    ax = axes[0, 0]
    y = np.arange(len(order))[::-1]
    err = None if errors is None else np.asarray(errors, dtype=float).ravel()[order]
    ax.barh(y, s[order], xerr=err, color="tab:blue", alpha=0.7, capsize=2)
    ax.set_yticks(y)
    ax.set_yticklabels([str(labels[i]) for i in order], fontsize="small")
    if _wants_log(s[order], logx):
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.grid(alpha=0.3, axis="x")
    head = title or f"best {len(order)} of {s.size} candidates"
    ax.set_title(head + (f" ({n_bad} non-finite)" if n_bad else ""))
    return save_figure(fig, path, formats, dpi)


def pareto_front(a, b) -> np.ndarray:
    """Indices of the points not dominated when minimising both ``a`` and ``b`` (finite only)."""
    a, b = np.asarray(a, dtype=float).ravel(), np.asarray(b, dtype=float).ravel()
    idx = [i for i in np.argsort(a, kind="stable") if np.isfinite(a[i]) and np.isfinite(b[i])]
    front, best = [], np.inf
    for i in idx:
        if b[i] < best:
            front.append(i)
            best = b[i]
    return np.asarray(front, dtype=int)


def plot_pareto(
    tracking,
    effort,
    labels: Sequence[str],
    path: str | Path,
    *,
    xlabel: str = "tracking: RMS error [deg]",
    ylabel: str = "effort: std torque [N m]",
    annotate: bool | None = None,
    title: str | None = None,
    formats: Sequence[str] | None = None,
    dpi: int = 150,
) -> list[Path]:
    """Tracking against effort per candidate/controller with the Pareto front (both minimised).

    Labels are written next to the points when ``annotate`` (default: 25 points or fewer; else
    only the front's).
    """
    x, y = np.asarray(tracking, dtype=float).ravel(), np.asarray(effort, dtype=float).ravel()
    if not (x.size == y.size == len(labels)):
        raise ValueError(
            f"tracking, effort, labels: expected equal lengths, "
            f"got {x.size}, {y.size}, {len(labels)}"
        )
    ok = np.isfinite(x) & np.isfinite(y)
    front = pareto_front(x, y)
    fig, axes = _figure(1, 1, 6.0, 4.5)
    ax = axes[0, 0]
    ax.scatter(x[ok], y[ok], s=18, color="tab:gray", alpha=0.7, label="candidates")
    if front.size:
        ax.plot(x[front], y[front], "-o", color="tab:red", ms=5, lw=1.2, label="Pareto front")
    show = range(x.size) if (annotate if annotate is not None else ok.sum() <= 25) else front
    for i in show:
        if ok[i]:
            ax.annotate(
                str(labels[i]),
                (x[i], y[i]),
                fontsize="x-small",
                xytext=(3, 3),
                textcoords="offset points",
            )
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    n_bad = int((~ok).sum())
    ax.set_title(
        (title or "tracking vs effort") + (f" ({n_bad} non-finite left out)" if n_bad else "")
    )
    return save_figure(fig, path, formats, dpi)


def plot_refinement(
    history_train,
    history_heldout,
    path: str | Path,
    *,
    steps_train=None,
    steps_heldout=None,
    ylabel: str = "objective",
    logy: bool | None = None,
    title: str | None = None,
    formats: Sequence[str] | None = None,
    dpi: int = 150,
) -> list[Path]:
    """Objective over refinement steps on the training and held-out samples.

    ``history_heldout`` may be ``None`` or evaluated at other steps (``steps_heldout``; default
    spread evenly over the training steps).
    """
    tr = np.asarray(history_train, dtype=float).ravel()
    st = np.arange(tr.size) if steps_train is None else np.asarray(steps_train, dtype=float).ravel()
    fig, axes = _figure(1, 1, 6.0, 4.0)
    ax = axes[0, 0]
    ax.plot(st, tr, color="tab:blue", lw=1.2, label="train")
    values = [tr]
    if history_heldout is not None:
        ho = np.asarray(history_heldout, dtype=float).ravel()
        if steps_heldout is not None:
            sh = np.asarray(steps_heldout, dtype=float).ravel()
        else:
            sh = np.linspace(st[0] if st.size else 0, st[-1] if st.size else 0, ho.size)
        ax.plot(sh, ho, "o-", color="tab:orange", lw=1.2, ms=3, label="held-out")
        values.append(ho)
    if _wants_log(np.concatenate(values), logy):
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title or "gradient refinement")
    return save_figure(fig, path, formats, dpi)


def _sweep_line(ax, x, y, color, label):
    y = np.asarray(y, dtype=float)
    if y.ndim == 1:
        ax.plot(x, y, "o-", color=color, lw=1.2, ms=4, label=label)
        return
    y = np.where(np.isfinite(y), y, np.nan)
    with warnings.catch_warnings():  # all-NaN rows (every sample diverged) give NaN quietly
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(y, axis=1)
        lo, hi = np.nanpercentile(y, 25, axis=1), np.nanpercentile(y, 75, axis=1)
    ax.plot(
        x,
        med,
        "o-",
        color=color,
        lw=1.2,
        ms=4,
        label=f"{label} (median, IQR)" if label else "median, IQR",
    )
    ax.fill_between(x, lo, hi, color=color, alpha=0.2)


def plot_sweep(
    param_values: Sequence,
    objective,
    path: str | Path,
    *,
    param_name: str = "parameter",
    objective_name: str = "objective",
    logx: bool = False,
    logy: bool | None = None,
    title: str | None = None,
    diverged=None,
    formats: Sequence[str] | None = None,
    dpi: int = 150,
) -> list[Path]:
    """Objective against a swept parameter (``logy``: log objective axis; default when the
    values are positive and span more than 100x).

    ``objective``: (P,) one value per parameter value, (P, S) samples per value (median and IQR
    band), or a mapping label -> either (one line per label, e.g. per controller). Non-numeric
    parameter values (profiles, names) are placed evenly and labelled. ``diverged``: the fraction
    of diverged samples per point, like ``objective`` ((P,) per series): ringed in black.
    """
    vals = list(param_values)
    try:
        x = np.asarray(vals, dtype=float)
        numeric = x.ndim == 1
    except (TypeError, ValueError):
        numeric = False
    if not numeric:
        x = np.arange(len(vals), dtype=float)
    series = objective if isinstance(objective, Mapping) else {"": objective}
    colors = controller_colors([k for k in series if k])
    fig, axes = _figure(1, 1, 6.0, 4.0)
    ax = axes[0, 0]
    for label, y in series.items():
        if np.asarray(y).shape[:1] != (len(vals),):
            raise ValueError(
                f"objective{'[' + repr(label) + ']' if label else ''}: expected {len(vals)} rows "
                f"(one per parameter value), got shape {np.asarray(y).shape}"
            )
        _sweep_line(ax, x, y, colors.get(label, "tab:blue"), label)
    ringed, div = False, diverged if isinstance(diverged, Mapping) else {"": diverged}
    for label, y in series.items():
        d = np.zeros(len(vals)) if div.get(label) is None else np.asarray(div[label], float)
        hit = np.nanmax(d.reshape(len(vals), -1), axis=1) > 0
        if hit.any():  # the (median) objective of those points, ringed
            yv = np.asarray(y, float).reshape(len(vals), -1)[hit]
            yv = [np.median(r[np.isfinite(r)]) if np.isfinite(r).any() else np.nan for r in yv]
            ax.plot(x[hit], yv, "o", ms=10, mfc="none", mec="black", mew=1.5,
                    label=None if ringed else "samples diverged (penalty included)")  # fmt: skip
            ringed = True
    if not numeric:
        ax.set_xticks(x)
        ax.set_xticklabels([str(v) for v in vals], rotation=20, fontsize="small")
    elif logx:
        ax.set_xscale("log")
    allv = np.concatenate([np.asarray(y, dtype=float).ravel() for y in series.values()])
    if _wants_log(allv, logy):
        ax.set_yscale("log")
    ax.set_xlabel(param_name)
    ax.set_ylabel(objective_name)
    ax.grid(alpha=0.3)
    if any(series) or np.asarray(next(iter(series.values()))).ndim == 2 or ringed:
        ax.legend(loc="best", fontsize="small")
    ax.set_title(title or f"{objective_name} vs {param_name}")
    return save_figure(fig, path, formats, dpi)


def _display(channels, a) -> np.ndarray:
    return np.stack([c.to_display(a[:, j]) for j, c in enumerate(channels)], axis=1)


def study_figures(out, config, report, results, trajectories, studies, mc) -> None:
    """A study's figures: ``tracking[_variant].png`` (outputs and inputs of every result key,
    limited copies included), ``zoom[_variant].png`` (the predictive controllers' inputs where
    they change most) and, over Monte-Carlo samples, ``boxplots.png`` (one panel per statistic,
    the diverged count under each box)."""
    fmt, dpi = list(config.output.formats), config.output.dpi
    for v, study in studies.items():
        plant = study.plant
        tag = "" if v is None else f"_{v}"
        names = [n for n in trajectories if (n.partition("@")[2] or None) == v]
        if not names:
            continue
        t = np.arange(study.steps) * config.scenario.Ts
        ref = _display(plant.outputs, trajectories[names[0]]["r"])
        ys = {n.partition("@")[0]: _display(plant.outputs, trajectories[n]["y"]) for n in names}
        us = {n.partition("@")[0]: _display(plant.inputs, trajectories[n]["u"]) for n in names}
        plot_tracking(
            t,
            ref,
            ys,
            us,
            out / f"tracking{tag}.png",
            joint_names=[c.name for c in plant.outputs],
            output_labels=[c.label for c in plant.outputs],
            input_labels=[c.label for c in plant.inputs],
            title=f"{config.name}: outputs and inputs" + (f" ({v})" if v else ""),
            formats=fmt,
            dpi=dpi,
            diverged_at={
                n.partition("@")[0]: int(trajectories[n].get("diverged_at", -1)) for n in names
            },
        )
        pred = {
            k: u for k, u in us.items() if getattr(study.controllers.get(k), "type", "") == "npgmv"
        }
        if pred:
            plot_zoom(
                t,
                pred,
                None,
                out / f"zoom{tag}.png",
                input_labels=[c.label for c in plant.inputs],
                formats=fmt,
                dpi=dpi,
            )
    if not mc:
        return
    plant = next(iter(studies.values())).plant
    stats, div = {}, {}
    for n, res in results.items():
        s = res["samples"]
        ok = ~s["diverged"]
        div[n] = int(np.sum(~ok))
        d = {f"RMS err {c.label}": s["rms_error"][ok, j] for j, c in enumerate(plant.outputs)}
        d.update({f"std {c.label}": s["std_control"][ok, j] for j, c in enumerate(plant.inputs)})
        stats[n] = d
    plot_mc_boxplots(stats, out / "boxplots.png", diverged=div, formats=fmt, dpi=dpi)
