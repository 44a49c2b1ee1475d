"""The force-depth plot (matplotlib, Agg): layers shaded, boundaries, thresholds, key numbers."""

from __future__ import annotations

import io
from typing import Any, Literal

import matplotlib

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402  (after choosing the backend)

from services import labels  # noqa: E402
from services.force import SimulationResult  # noqa: E402


def force_plot(
    result: SimulationResult,
    *,
    fmt: Literal["png", "svg"],
    title: str = "",
    safety: dict[str, Any] | None = None,
) -> bytes:
    """Render the simulated thrust along the path as PNG or SVG bytes.

    The layers the path crosses are shaded in the colours of ``services.labels``; ``safety``
    (the verdict) puts a red banner over the plot when the stop is not feasible.
    """
    fig = Figure(figsize=(9, 5), dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    x, f = result.depth_mm, result.force_n
    b = result.boundaries.as_dict()
    shown: set[str] = set()
    for la in result.layers:
        kind = labels.LAYER_KINDS[la.kind]
        ax.axvspan(
            la.start_mm,
            la.end_mm,
            color=kind.colour,
            alpha=0.15,
            lw=0,
            label=None if kind.key in shown else kind.name,
        )
        shown.add(kind.key)
    for name, v in b.items():
        if v is not None:
            ax.axvline(v, color="#8a6d4b", lw=0.8, ls="--")
            ax.annotate(
                f"{name} {v:.2f}",
                (v, 1.0),
                xycoords=("data", "axes fraction"),
                rotation=90,
                va="top",
                ha="right",
                fontsize=7,
                color="#5b4630",
            )
    ax.plot(x, f, color="#1f4e79", lw=1.4, label="thrust F_t")
    th = result.thresholds
    if th is not None:
        for name, v, c in (
            ("f_th1 = f_th4", th.f_th1, "#2e7d32"),
            ("f_th2", th.f_th2, "#c62828"),
            ("f_th3", th.f_th3, "#ef6c00"),
        ):
            ax.axhline(v, color=c, lw=0.9, ls=":", label=f"{name} {v:.2f} N")
    for name, v in (result.predicted_switch_mm or {}).items():
        if v is not None:
            ax.axvline(v, color="#6a1b9a", lw=0.8, alpha=0.7)
            ax.annotate(
                name,
                (v, 0.02),
                xycoords=("data", "axes fraction"),
                fontsize=7,
                color="#6a1b9a",
                rotation=90,
                va="bottom",
                ha="left",
            )
    k = result.key
    lines = []
    for name, v, unit in (
        ("f_peak1", k.f_peak1, "N"),
        ("f_s", k.f_s, "N"),
        ("f_peak2", k.f_peak2, "N"),
        ("h_p1", k.h_p1, "mm"),
        ("h_s", k.h_s, "mm"),
        ("h_p2", k.h_p2, "mm"),
    ):
        lines.append(f"{name} = {'—' if v is None else f'{v:.2f} {unit}'}")
    ax.text(
        0.99,
        0.97,
        "\n".join(lines),
        transform=ax.transAxes,
        ha="right",
        va="top",
        fontsize=8,
        family="monospace",
        bbox={"boxstyle": "round", "fc": "white", "ec": "#bbbbbb", "alpha": 0.9},
    )
    ax.set_xlabel("tip depth along the path (mm)")
    ax.set_ylabel("thrust force (N)")
    ax.set_xlim(float(x[0]), float(x[-1]))
    ax.set_ylim(bottom=0)
    ax.set_title(title or "Simulated thrust force")
    if safety is not None and not safety["stop_feasible"]:
        ax.text(
            0.5,
            0.5,
            "AUTOMATIC STOP NOT FEASIBLE\n" + "\n".join(safety["reasons"][:3]),
            transform=ax.transAxes,
            ha="center",
            va="center",
            fontsize=8,
            color="white",
            wrap=True,
            bbox={"boxstyle": "round", "fc": "#b91c1c", "ec": "#7f1d1d", "alpha": 0.9},
        )
    ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt)
    return buf.getvalue()
