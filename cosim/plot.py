"""The paper's figures from cosim results (matplotlib is imported here and nowhere else).

Every function takes tidy DataFrames (as written by ``cosim run`` / ``cosim merge``) and returns
a matplotlib Figure; :func:`save` writes it as PNG.

* :func:`platoon_figure` - gaps, speeds, accelerations and EB status of every vehicle
  (paper Figs. 4 and 5) from one run's ``timeseries.csv``;
* :func:`eb_zoom_figure` - EB status of every vehicle in a time window for two runs
  (paper Fig. 6, [17 s, 28 s]);
* :func:`eb_vs_per_figure` - mean total EB duration vs PER, one line per look-ahead depth
  (paper Fig. 7) from merged ``metrics.csv``;
* :func:`prediction_error_figure` - mean and 95th percentile of the absolute speed error per
  prediction step, GP vs shared MPC plan (paper Fig. 3) from ``predictions.csv``.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

__all__ = ["platoon_figure", "eb_zoom_figure", "eb_vs_per_figure", "prediction_error_figure",
           "metric_vs_axis_figure", "save"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colours(n: int):
    plt = _plt()
    cmap = plt.get_cmap("viridis")
    return [cmap(i / max(n - 1, 1)) for i in range(n)]


def platoon_figure(ts: pd.DataFrame, title: str = ""):
    """Gaps, speeds, accelerations and EB status per vehicle (paper Figs. 4-5)."""
    plt = _plt()
    vehicles = sorted(ts.vehicle.unique())
    col = _colours(len(vehicles))
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for c, v in zip(col, vehicles, strict=True):
        d = ts[ts.vehicle == v]
        if v > 0:
            axes[0].plot(d.t_s, d.gap_m, color=c, lw=1, label=f"{v}")
        axes[1].plot(d.t_s, d.v_mps, color=c, lw=1, label=f"{v}")
        axes[2].plot(d.t_s, d.a_mps2, color=c, lw=1)
        if v > 0:
            eb = d.eb.to_numpy().astype(float)
            axes[3].fill_between(d.t_s, v - 0.4 * eb, v + 0.4 * eb, step="post", color=c,
                                 lw=0)
    axes[0].set_ylabel("gap [m]")
    axes[1].set_ylabel("speed [m/s]")
    axes[2].set_ylabel("accel. [m/s$^2$]")
    axes[3].set_ylabel("EB (vehicle)")
    axes[3].set_yticks(vehicles[1:])
    axes[3].set_xlabel("time [s]")
    axes[1].legend(ncol=5, fontsize=7, loc="upper right", title="vehicle")
    for ax in axes:
        ax.grid(alpha=0.3)
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    return fig


def eb_zoom_figure(runs: dict[str, pd.DataFrame], window_s: tuple[float, float] = (17.0, 28.0)):
    """EB status per vehicle inside ``window_s`` for several runs, one panel each (Fig. 6)."""
    plt = _plt()
    fig, axes = plt.subplots(len(runs), 1, figsize=(8, 2.6 * len(runs)), sharex=True,
                             squeeze=False)
    for ax, (label, ts) in zip(axes[:, 0], runs.items(), strict=True):
        d = ts[(ts.t_s >= window_s[0]) & (ts.t_s <= window_s[1]) & (ts.vehicle > 0)]
        vehicles = sorted(d.vehicle.unique())
        for c, v in zip(_colours(len(vehicles)), vehicles, strict=True):
            e = d[d.vehicle == v]
            ax.fill_between(e.t_s, v - 0.4 * e.eb, v + 0.4 * e.eb, step="post", color=c, lw=0)
        ax.set_yticks(vehicles)
        ax.set_ylabel("vehicle")
        ax.set_title(f"{label}: EB status", fontsize=10)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def eb_vs_per_figure(metrics: pd.DataFrame, per_col: str = "channel.per",
                     r_col: str = "topology.r", metric: str = "eb_duration_s"):
    """Mean (over trials) total EB duration vs PER, one line per r (Fig. 7), with 95% CIs."""
    plt = _plt()
    d = metrics[(metrics.metric == metric) & (metrics.vehicle.astype(str) == "all")]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    rs = sorted(d[r_col].unique())
    for c, r in zip(_colours(len(rs)), rs, strict=True):
        g = d[d[r_col] == r].groupby(per_col)["value"]
        mean, sem = g.mean(), g.sem().fillna(0.0)
        ax.errorbar(mean.index, mean.values, yerr=1.96 * sem.values, color=c, marker="o",
                    ms=3, lw=1.2, capsize=2, label=f"{r}-look-ahead")
    ax.set_xlabel("packet error rate")
    ax.set_ylabel("total EB duration [s] (mean, 95% CI)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    return fig


def metric_vs_axis_figure(metrics: pd.DataFrame, x_col: str, group_col: str | None,
                          metric: str, vehicle: str = "all", ylabel: str | None = None):
    """A metric's mean over trials (95% CI) against one axis, one line per group."""
    plt = _plt()
    d = metrics[(metrics.metric == metric) & (metrics.vehicle.astype(str) == vehicle)]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    groups = [None] if group_col is None else sorted(d[group_col].unique(), key=str)
    for c, gv in zip(_colours(len(groups)), groups, strict=True):
        sel = d if gv is None else d[d[group_col] == gv]
        g = sel.groupby(x_col)["value"]
        mean, sem = g.mean(), g.sem().fillna(0.0)
        ax.errorbar(mean.index, mean.values, yerr=1.96 * sem.values, color=c, marker="o",
                    ms=3, lw=1.2, capsize=2, label=None if gv is None else f"{gv}")
    ax.set_xlabel(x_col)
    ax.set_ylabel(ylabel or f"{metric} ({vehicle})")
    ax.grid(alpha=0.3)
    if group_col is not None:
        ax.legend(fontsize=8, title=group_col)
    fig.tight_layout()
    return fig


def prediction_errors(pred: pd.DataFrame) -> pd.DataFrame:
    """Mean and 95th percentile of |forecast - truth| per step, GP vs shared plan."""
    out = []
    for name, col in (("gp", "gp_mean_mps"), ("plan", "plan_mps")):
        err = (pred[col] - pred["true_mps"]).abs()
        ok = err.notna()
        g = err[ok].groupby(pred.loc[ok, "step"])
        out.append(pd.DataFrame({"method": name, "step": g.mean().index,
                                 "mean_abs_error_mps": g.mean().values,
                                 "p95_abs_error_mps": g.quantile(0.95).values,
                                 "samples": g.size().values}))
    return pd.concat(out, ignore_index=True)


def prediction_error_figure(pred: pd.DataFrame, step_s: float = 0.1):
    """Mean and 95th percentile of the absolute speed error per step (Fig. 3)."""
    plt = _plt()
    e = prediction_errors(pred)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, c, label in (("gp", "tab:blue", "GP"), ("plan", "tab:orange", "shared MPC")):
        d = e[e.method == name]
        ax.plot(d.step * step_s, d.mean_abs_error_mps, color=c, marker="o", label=f"{label} mean")
        ax.plot(d.step * step_s, d.p95_abs_error_mps, color=c, ls="--", marker="s",
                label=f"{label} 95th pct")
    ax.set_xlabel("prediction horizon [s]")
    ax.set_ylabel("absolute speed error [m/s]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def save(fig, path: str | Path, dpi: int = 130) -> Path:
    """Write ``fig`` as PNG and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)
    return path
