"""The twin's report: JSON, console summary (rich) and a PNG (matplotlib, Agg)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from twin.datasets import Experiment
from twin.diagnose import Identification
from twin.fit import Model, replay

KEYS = ("q", "v", "a", "u")


def _err(e: dict[str, float] | None) -> dict[str, float] | None:
    return None if e is None else {k: float(e[k]) for k in KEYS}


def _model_block(model: Model, relerr: dict[str, float],
                 vrelerr: dict[str, float] | None) -> dict[str, Any]:
    return {
        "effects": model.names,
        "params": model.params(),
        "relerr": _err(relerr),
        "validation_relerr": _err(vrelerr),
        "model": model.to_dict(),
    }


def to_json(ident: Identification, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """The report as a JSON-ready dict (relerr values in percent; null without validation)."""
    out: dict[str, Any] = {
        "baseline": _model_block(ident.baseline, ident.baseline_relerr,
                                 ident.baseline_validation_relerr),
        "steps": [
            {
                "effect": s.effect,
                "evidence": s.evidence,
                "score": float(s.score),
                "params": s.params,
                "relerr_before": _err(s.relerr_before),
                "relerr_after": _err(s.relerr_after),
                "validation_relerr_before": _err(s.validation_relerr_before),
                "validation_relerr_after": _err(s.validation_relerr_after),
                "candidates": [
                    {"effect": n, "score": sc, "evidence": ev} for n, sc, ev in s.candidates
                ],
                "model_params": s.model.params(),
                "idim": {"values": s.idim_values, "std": s.idim_std},
            }
            for s in ident.steps
        ],
        "final": _model_block(ident.final, ident.final_relerr, ident.final_validation_relerr),
        "rejected": [{"effect": n, "score": sc, "evidence": ev} for n, sc, ev in ident.rejected],
        "idim": {"values": ident.idim.values, "std": ident.idim.std,
                 "force_relerr": ident.idim.relerr},
        "sensor": ident.sensor,
        "noise_floor_u": float(ident.noise_floor_u),
        "criterion": ident.criterion,
        "known_disturbance_gain": ident.known_disturbance_gain,
        "removed": [{"effect": n, "reason": why} for n, why in ident.removed],
        "validation_findings": [
            {
                "effect": f.effect,
                "evidence": f.evidence,
                "params": f.params,
                "validation_relerr_without": _err(f.validation_relerr_without),
                "validation_relerr_with": _err(f.validation_relerr_with),
            }
            for f in ident.validation_findings
        ],
    }
    if meta:
        out["meta"] = meta
    return out


def write_json(ident: Identification, path: str | Path, meta: dict[str, Any] | None = None) -> None:
    Path(path).write_text(json.dumps(to_json(ident, meta), indent=2))


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def print_summary(ident: Identification, console: Console | None = None) -> None:
    console = console or Console()
    console.print(f"[bold]baseline[/bold]: {', '.join(['mass', *ident.baseline.names])}")
    for i, s in enumerate(ident.steps, 1):
        params = ", ".join(f"{k.split('.', 1)[1]}={_fmt(v)}" for k, v in s.params.items())
        console.print(f"[bold]step {i}: +{s.effect}[/bold] (score {s.score:.3f}) {params}")
        console.print(f"    evidence: {s.evidence}")
    if not ident.steps:
        console.print("no effect beyond the baseline helps")
    table = Table(title="relative errors, %")
    table.add_column("model", no_wrap=True)
    for k in KEYS:
        table.add_column(f"est {k}", justify="right")
    has_val = ident.final_validation_relerr is not None
    if has_val:
        for k in KEYS:
            table.add_column(f"val {k}", justify="right")
    rows = [("baseline", ident.baseline_relerr, ident.baseline_validation_relerr)]
    rows += [(f"+{s.effect}", s.relerr_after, s.validation_relerr_after) for s in ident.steps]
    rows.append(("final", ident.final_relerr, ident.final_validation_relerr))
    for name, e, ve in rows:
        cells = [f"{e[k]:.3g}" for k in KEYS]
        if has_val and ve is not None:
            cells += [f"{ve[k]:.3g}" for k in KEYS]
        table.add_row(name, *cells)
    console.print(table)
    fp = ", ".join(f"{k}={_fmt(v)}" for k, v in ident.final.params().items())
    console.print(f"[bold]final[/bold]: {fp}")
    for name, why in ident.removed:
        console.print(f"[bold]removed[/bold] {name}: {why}")
    for f in ident.validation_findings:
        params = ", ".join(f"{k.split('.', 1)[1]}={_fmt(v)}" for k, v in f.params.items())
        console.print(f"[bold]validation finding: {f.effect}[/bold] {params}")
        console.print(f"    evidence: {f.evidence}; validation u "
                      f"{f.validation_relerr_without['u']:.3g} % -> "
                      f"{f.validation_relerr_with['u']:.3g} % with it")


def plot(ident: Identification, est: Experiment, path: str | Path,
         val: Experiment | None = None, use_known: bool = True) -> None:
    """Measured vs simulated u and position (baseline and final), residuals, step evidence."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp = val if val is not None else est
    which = "validation" if val is not None else "estimation"
    g = ident.known_disturbance_gain.get(which, 1.0)
    if use_known and exp.known_v is not None and g != 1.0:
        from dataclasses import replace

        exp = replace(exp, known_v=exp.known_v * g)
    sb = replay(ident.baseline, exp, use_known=use_known)
    sf = replay(ident.final, exp, use_known=use_known)
    fig, ax = plt.subplots(5, 1, figsize=(11, 14), constrained_layout=True,
                           gridspec_kw={"height_ratios": [3, 2, 2, 2, 1.2]})
    ax[0].plot(exp.t, exp.vir, "k", lw=0.8, label="measured vir")
    ax[0].plot(exp.t, sb.u, "tab:red", lw=0.6, alpha=0.7, label="baseline")
    ax[0].plot(exp.t, sf.u, "tab:blue", lw=0.6, alpha=0.8, label="final")
    ax[0].set_ylabel("u, V")
    ax[0].set_title(f"{exp.name or which}: control voltage ({which} set)")
    ax[0].legend(loc="upper right")
    # the position is tracked to micrometres: show measured minus simulated
    ax[1].plot(exp.t, (exp.qm - sb.q) * 1e6, "tab:red", lw=0.6, alpha=0.7,
               label="qm - q_sim, baseline")
    ax[1].plot(exp.t, (exp.qm - sf.q) * 1e6, "tab:blue", lw=0.6, alpha=0.8,
               label="qm - q_sim, final")
    ax[1].set_ylabel("position error, um")
    ax[1].legend(loc="upper right")
    ax[2].plot(exp.t, exp.vir - sb.u, "tab:red", lw=0.5, alpha=0.7, label="residual, baseline")
    ax[2].plot(exp.t, exp.vir - sf.u, "tab:blue", lw=0.5, alpha=0.8, label="residual, final")
    ax[2].set_ylabel("vir - u_sim, V")
    ax[2].set_xlabel("t, s")
    ax[2].legend(loc="upper right")
    names = ["baseline", *[f"+{s.effect}" for s in ident.steps]]
    ue = [ident.baseline_relerr["u"], *[s.relerr_after["u"] for s in ident.steps]]
    x = np.arange(len(names))
    ax[3].bar(x - 0.2, ue, 0.4, label="estimation u error, %")
    if ident.final_validation_relerr is not None and ident.baseline_validation_relerr is not None:
        ve = [ident.baseline_validation_relerr["u"],
              *[(s.validation_relerr_after or {}).get("u", np.nan) for s in ident.steps]]
        ax[3].bar(x + 0.2, ve, 0.4, label="validation u error, %")
    ax[3].set_xticks(x, names)
    ax[3].set_ylabel("relative error, %")
    ax[3].legend(loc="upper right")
    text = "\n".join(f"{i}. {s.effect} (score {s.score:.3f}): {s.evidence}"
                     for i, s in enumerate(ident.steps, 1)) or "no effect beyond the baseline"
    ax[4].axis("off")
    ax[4].set_title("steps and their evidence", loc="left")
    ax[4].text(0.0, 1.0, text, transform=ax[4].transAxes, va="top", fontsize=7,
               family="monospace", wrap=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
