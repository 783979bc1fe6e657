"""A PNG of a run: the path in the plane with the target, the errors, and v_c, w_c against time."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import ConfigError


class PlotUnavailableError(ConfigError):
    """matplotlib, the optional extra ``wmr-hil[plot]``, is not installed."""


def require_matplotlib() -> None:
    """PlotUnavailableError (a ConfigError: exit 2) unless matplotlib imports: call before a long run."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as err:
        raise PlotUnavailableError("matplotlib is not installed: pip install 'wmr-hil[plot]' for plots") from err


def plot_trace(
    traces: object,
    target_points: NDArray[np.float64],
    path: str | Path,
    title: str = "",
    labels: Sequence[str] | None = None,
) -> None:
    """Write the plot of one trace, or of several (a sequence) overlaid, to ``path``.

    A trace is any object with arrays t, x, y, theta, v, w, e_t, e_o (``SimTrace`` or a demo's log).
    """
    try:
        import matplotlib
    except ImportError as err:
        raise PlotUnavailableError("matplotlib is not installed: pip install 'wmr-hil[plot]' for plots") from err

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    many = list(traces) if isinstance(traces, list | tuple) else [traces]
    names = list(labels) if labels else [f"run {k}" for k in range(len(many))]
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax_path, ax_err, ax_v, ax_w = axes[0, 0], axes[0, 1], axes[1, 0], axes[1, 1]
    ax_path.scatter(target_points[:, 0], target_points[:, 1], marker="s", color="k", label="target")
    ax_path.plot([0], [0], "g*", markersize=14, label="goal F*")
    for tr, name in zip(many, names, strict=True):
        (line,) = ax_path.plot(tr.x, tr.y, label=name)
        ax_path.plot(tr.x[0], tr.y[0], "o", color=line.get_color())
        ax_err.semilogy(tr.t, np.maximum(tr.e_t, 1e-6), color=line.get_color(), label=f"|e_t| m, {name}")
        c = line.get_color()
        ax_err.semilogy(tr.t, np.maximum(np.abs(tr.e_o), 1e-6), "--", color=c, label=f"|e_o| rad, {name}")
        ax_v.plot(tr.t, tr.v, color=line.get_color(), label=name)
        ax_w.plot(tr.t, tr.w, color=line.get_color(), label=name)
    ax_path.set(xlabel="X* (m, forward)", ylabel="Y* (m, left)", title="path in F*")
    ax_path.axis("equal")
    ax_path.legend(fontsize=8)
    ax_err.set(xlabel="t (s)", title="errors")
    ax_err.legend(fontsize=7)
    ax_v.set(xlabel="t (s)", ylabel="v_c (m/s)", title="linear velocity")
    ax_w.set(xlabel="t (s)", ylabel="w_c (rad/s)", title="angular velocity")
    for ax in (ax_err, ax_v, ax_w):
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
