"""Figures of the paper's experiment (matplotlib, written to PNG files; no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _plt() -> Any:  # matplotlib.pyplot, imported on first use
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def finish(fig: Any, ax: Any, path: Path, *, xlabel: str, ylabel: str, title: str, legend: bool = True) -> Path:
    """Label, lay out, save (PNG, 120 dpi) and close one figure; returns its path."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if legend:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    _plt().close(fig)
    return path


def paper_figures(figs: dict[str, Any], out: Path) -> list[Path]:
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    attacked = list(figs["attacked"])

    # Fig. "MSE": expected mean squared error in normal operation.
    nm = figs["normal"]
    fig, ax = plt.subplots(figsize=(7, 4))
    k = np.arange(len(nm["mse_kf"]))
    ax.plot(k, nm["mse_kf"], label=f"centralized KF (mean {nm['mse_kf'].mean():.2f})")
    ax.plot(k, nm["mse_fusion"], label=f"MVUB fusion (mean {nm['mse_fusion'].mean():.2f})")
    ax.plot(k, nm["tr_kf"], "--", lw=0.8, color="C0", label="tr P (KF, theory)")
    ax.plot(k, nm["tr_fusion"], "--", lw=0.8, color="C1", label="tr P (fusion, theory)")
    paths.append(finish(fig, ax, out / "fig1_normal_mse.png",
                        xlabel="step k",
                        ylabel="mean squared error",
                        title="Normal operation: Monte Carlo MSE vs time"))

    # Fig. "unstableerror": estimation error under the oracle attack.
    orc = figs["oracle"]
    fig, ax = plt.subplots(figsize=(7, 4))
    k = np.arange(orc["err_fused"].shape[1])
    for name, arr, c in (("MVUB fusion", orc["err_fused"], "C1"), ("centralized KF", orc["err_kf"], "C0")):
        med = np.median(arr, axis=0)
        lo, hi = np.percentile(arr, [10, 90], axis=0)
        ax.semilogy(k, med, color=c, label=f"{name} (median, 10-90%)")
        ax.fill_between(k, lo, hi, color=c, alpha=0.2)
    paths.append(finish(fig, ax, out / "fig2_oracle_error.png",
                        xlabel="step k",
                        ylabel="||x - x_hat||",
                        title="Oracle attack (leaked schedule): estimation error"))

    # Fig. "residues": per-sensor residues under the oracle attack (run 0).
    run0 = orc["run0"]
    z = run0["z"]
    fig, ax = plt.subplots(figsize=(7, 4))
    k = np.arange(z.shape[0])
    for s in range(z.shape[1]):
        ax.plot(k, z[:, s], lw=0.6, color="C3" if s in attacked else "C7",
                label=("attacked sensors" if s == attacked[0] else None) if s in attacked else
                ("honest sensors" if s == 0 else None))
    ax.axhline(3, ls=":", color="k", lw=0.8)
    ax.axhline(-3, ls=":", color="k", lw=0.8)
    paths.append(finish(fig, ax, out / "fig3_oracle_residues.png",
                        xlabel="step k",
                        ylabel="normalized residue z",
                        title="Oracle attack: local residues look normal (run 0)"))

    # Fig. "identfig": error of both estimators under the guessing attack, identification marked.
    kappa0 = next(iter(figs["guess"]))
    g0 = figs["guess"][kappa0][0]
    fig, ax = plt.subplots(figsize=(7, 4))
    k = np.arange(len(g0["err_fused"]))
    ax.semilogy(k, g0["err_fused"], color="C1", label="MVUB fusion")
    ax.semilogy(k, g0["err_kf"], color="C0", label="centralized KF")
    q = g0["quarantined"]
    for s in attacked:
        hit = np.flatnonzero(q[:, s])
        if hit.size:
            ax.axvline(hit[0], color="C3", lw=0.7, ls="--")
    if g0["detect"] is not None:
        ax.axvline(g0["detect"], color="k", lw=0.8, ls=":", label=f"first alarm (k={g0['detect']})")
    if g0["identify"] is not None:
        ax.axvline(g0["identify"], color="C3", lw=1.5, label=f"all attacked removed (k={g0['identify']})")
    for b in range(0, len(k), 30):
        ax.axvspan(b, b + 0.3, color="0.8")
    paths.append(finish(fig, ax, out / "fig4_guess_identification.png",
                        xlabel="step k (grey ticks: mode switches; dashed red: a sensor quarantined)",
                        ylabel="||x - x_hat||",
                        title=f"Guessing attacker (kappa={kappa0}), run 0"))

    # Extra: distribution of identification steps per kappa.
    fig, ax = plt.subplots(figsize=(7, 4))
    for kappa, runs in figs["guess"].items():
        vals = np.array([r["identify"] if r["identify"] is not None else np.nan for r in runs], float)
        v = np.sort(vals[np.isfinite(vals)])
        if v.size:
            ax.step(v, np.arange(1, v.size + 1) / len(vals), where="post", label=f"kappa={kappa}")
    paths.append(finish(fig, ax, out / "fig5_identify_cdf.png",
                        xlabel="step by which every attacked sensor is quarantined",
                        ylabel="fraction of runs",
                        title="Guessing attacker: identification time (empirical CDF)"))
    return paths
