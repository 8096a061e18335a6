"""Figures: value slices with learned, verified and true safe-set contours (the paper's Fig. 3), and
training curves from the metrics logs. PNG files, readable axes, units and legends."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from reachcli import slices  # noqa: E402
from reachcli.files import atomic_buffer  # noqa: E402
from reachcli.rollout import policy_rollout  # noqa: E402
from systems.base import System  # noqa: E402


def _label(system: System, name: str) -> str:
    unit = system.unit(name)
    return f"{name} [{unit}]" if unit else name


def slice_grid(system: System, xdim: int, ydim: int, spec: dict, n: int = 201) -> tuple:
    """An n x n grid over two dimensions of the box of interest; the others mid-box or as the slice sets them."""
    sb = system.verify_bounds.numpy()
    xs = np.linspace(sb[xdim, 0], sb[xdim, 1], n)
    ys = np.linspace(sb[ydim, 0], sb[ydim, 1], n)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    states = np.tile(sb.mean(1), (n * n, 1))
    states[:, xdim], states[:, ydim] = X.ravel(), Y.ravel()
    states = slices.apply(system, torch.as_tensor(states, dtype=torch.float32), spec, keep=(xdim, ydim))
    return xs, ys, states


def plot_slice(system: System, vf, out: str | Path, xdim: str, ydim: str, spec: dict,
               delta: float | None = None, truth=None, labels=None, title: str = "", t: float = 0.0,
               rollouts: int = 0, rollout_dt: float = 0.0025, integrator: str = "euler") -> Path:
    """Heat map of V(x, t) with the learned BRT boundary (dashed), the verified set (solid) and the truth.

    ``rollouts`` > 0 draws that many trajectories of the learned safe policy, started on the slice
    inside the verified set (the learned set without a delta), projected onto the two axes; each is
    verify's closed loop (:func:`reachcli.rollout.policy_rollout` at the verify's dt and integrator).
    """
    i, j = system.state_names.index(xdim), system.state_names.index(ydim)
    xs, ys, states = slice_grid(system, i, j, spec)
    tt = torch.full((states.shape[0],), t)
    v = vf.value(tt, states).detach().cpu().numpy().reshape(len(ys), len(xs))
    fig, ax = plt.subplots(figsize=(6.4, 5.0), constrained_layout=True)
    lim = max(abs(float(np.nanmin(v))), abs(float(np.nanmax(v))), 1e-6)
    cmap = "RdBu" if system.sign > 0 else "RdBu_r"  # blue is the good side
    im = ax.pcolormesh(xs, ys, v, cmap=cmap, vmin=-lim, vmax=lim, shading="auto")
    fig.colorbar(im, ax=ax, label=f"learned V(x, t={t:g})")
    kind = "BRT" if system.good_set == "safe" else "BRS"
    handles = []
    if np.nanmin(v) < 0 < np.nanmax(v):
        ax.contour(xs, ys, v, levels=[0.0], colors="k", linestyles="--", linewidths=1.5)
    handles.append(Line2D([], [], color="k", ls="--", label=f"learned {kind} boundary (V = 0)"))
    verified = f"verified {system.good_set} set"
    has_delta = delta is not None and math.isfinite(delta)
    if has_delta and np.nanmin(v) < delta < np.nanmax(v):
        ax.contour(xs, ys, v, levels=[delta], colors="k", linestyles="-", linewidths=2.0)
        handles.append(Line2D([], [], color="k", ls="-", lw=2, label=f"{verified} (V = delta = {delta:.3g})"))
    if truth is not None:
        g = truth.value(tt.double(), states.double()).detach().cpu().numpy().reshape(len(ys), len(xs))
        if np.nanmin(g) < 0 < np.nanmax(g):
            ax.contour(xs, ys, g, levels=[0.0], colors="gold", linestyles="-", linewidths=2.0)
        handles.append(Line2D([], [], color="gold", lw=2, label=f"ground-truth {kind} boundary"))
    if rollouts > 0:
        level = delta if has_delta else 0.0
        cand = np.flatnonzero(system.in_set(torch.as_tensor(v.ravel()), level).numpy())
        if cand.size:
            pick = cand[np.linspace(0, cand.size - 1, min(rollouts, cand.size)).round().astype(int)]
            cost, path = policy_rollout(system, vf, states[pick], t, rollout_dt, integrator, keep_path=True)
            bad = system.is_violation(cost).cpu().numpy()
            path = path.detach().cpu().numpy()
            for k in range(path.shape[1]):
                ax.plot(path[:, k, i], path[:, k, j], color="crimson" if bad[k] else "seagreen", lw=1.0)
                ax.plot(path[0, k, i], path[0, k, j], "o", color="k", ms=3)
            handles.append(Line2D([], [], color="seagreen", lw=1,
                                  label=f"safe-policy rollouts ({int((~bad).sum())} ok, {int(bad.sum())} violate)"))
    background = system.background_2d(xdim, ydim)
    if background is not None:  # a map (the F1TENTH track): drawn under the slice, its walls (l = 0) in brown
        img, extent = background
        ax.imshow(img, origin="lower", extent=extent, cmap="gray", alpha=0.35, zorder=0.5)
        lx = system.boundary(states).detach().cpu().numpy().reshape(len(ys), len(xs))
        if np.nanmin(lx) < 0 < np.nanmax(lx):
            ax.contour(xs, ys, lx, levels=[0.0], colors="saddlebrown", linewidths=1.2)
        handles.append(Line2D([], [], color="saddlebrown", lw=1.2, label="track walls (l = 0)"))
    circles = system.obstacles_2d(xdim, ydim)
    for cx, cy, r in circles:
        ax.add_patch(plt.Circle((cx, cy), r, facecolor="0.35", edgecolor="k", alpha=0.8, zorder=3))
    if circles:
        handles.append(Line2D([], [], marker="o", ls="", color="0.35", markersize=9, label="obstacle"))
    ax.set_xlim(xs[0], xs[-1])
    ax.set_ylim(ys[0], ys[-1])
    fixed = slices.fixed_values(system, spec)
    if labels is not None:
        near = np.ones(len(labels.t), dtype=bool)
        sb = system.state_bounds.numpy()
        for name, value in fixed.items():
            k = system.state_names.index(name)
            width = 0.1 * (sb[k, 1] - sb[k, 0])
            near &= np.abs(labels.x[:, k] - value) <= width
        if near.any():
            ax.scatter(labels.x[near, i], labels.x[near, j], c=labels.v[near], cmap=cmap, vmin=-lim, vmax=lim,
                       s=6, edgecolors="0.3", linewidths=0.2)
            handles.append(Line2D([], [], marker="o", ls="", color="0.5", label=f"labels near the slice ({near.sum()})",
                                  markersize=4))
    fixed_txt = slices.describe(spec) if len(spec) <= 4 else f"{len(spec)} states set"
    ax.set_xlabel(_label(system, xdim))
    ax.set_ylabel(_label(system, ydim))
    ax.set_title(title or f"{system.name}: V at t = {t:g}" + (f", {fixed_txt}" if fixed_txt else ""))
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.85)
    return _save(fig, out)


def training_series(metrics: list[str | Path]) -> list[tuple[str, np.ndarray, list[dict], bool]]:
    """``(phase, step on one axis, records, first log of its phase)`` per metrics log, in order: each phase
    starts where the last ended, and consecutive logs of one phase (a curriculum run as cluster segments,
    whose steps go on from segment to segment) share its start."""
    out, base, end, last, seen = [], 0, 0, None, set()
    for path in metrics:
        path = Path(path)
        if not path.exists():
            continue
        recs = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
        if not recs:
            continue
        phase = recs[0]["phase"]
        if phase != last:
            base, last = end, phase
        step = np.array([r["step"] for r in recs]) + base
        out.append((phase, step, recs, phase not in seen))
        seen.add(phase)
        end = int(step[-1])
    return out


def plot_training(metrics: list[str | Path], out: str | Path) -> Path:
    """Losses, lambda and the window over the steps of each phase's metrics log (one line colour per phase)."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.0), constrained_layout=True)
    colors: dict[str, str] = {}
    for phase, step, recs, first in training_series(metrics):
        c = colors.setdefault(phase, f"C{len(colors)}")

        def name(text: str, first: bool = first) -> str:
            return text if first else "_" + text  # one legend entry per phase

        axes[0].semilogy(step, _positive(recs, "data"), color=c, label=name(f"{phase}: data"))
        if phase != "pretrain":
            axes[0].semilogy(step, _positive(recs, "pde"), ls="--", color=c, label=name(f"{phase}: PDE residual"))
            axes[1].semilogy(step, [r["lam"] for r in recs], color=c, label=name(phase))
        axes[2].plot(step, [r["window"] for r in recs], color=c, label=name(phase))
    axes[0].set_title("losses (means)")
    axes[1].set_title("lambda")
    axes[2].set_title("window start t [s]")
    for ax in axes:
        ax.set_xlabel("step (all phases)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    return _save(fig, out)


def _positive(recs: list[dict], key: str) -> list[float]:
    """A loss with nothing to fit (no labels in the window yet) is 0: leave it out of a log plot."""
    return [r[key] if r[key] > 0 else np.nan for r in recs]


def _save(fig, out: str | Path) -> Path:
    out = Path(out)
    try:
        with atomic_buffer(out) as buf:
            fig.savefig(buf, dpi=130, format="png")
    finally:
        plt.close(fig)
    return out


def plot_panels(system: System, panels: list[dict], out: str | Path, xdim: str, ydim: str, spec: dict,
                truth=None, title: str = "") -> Path:
    """The paper's Fig. 3: one slice per method side by side. Each panel is ``{"title", "vf", "delta"}`` (a value
    function: its V = 0 dashed, its verified level solid) or ``{"title", "labels"}`` (a label set near the slice);
    the truth's boundary in gold on every panel."""
    i, j = system.state_names.index(xdim), system.state_names.index(ydim)
    xs, ys, states = slice_grid(system, i, j, spec)
    tt = torch.zeros(states.shape[0])
    g = truth.value(tt.double(), states.double()).detach().cpu().numpy().reshape(len(ys), len(xs)) \
        if truth is not None else None
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.4), constrained_layout=True,
                             squeeze=False)
    cmap = "RdBu" if system.sign > 0 else "RdBu_r"
    for ax, panel in zip(axes[0], panels, strict=True):
        if panel.get("vf") is not None:
            v = panel["vf"].value(tt, states).detach().cpu().numpy().reshape(len(ys), len(xs))
            lim = max(float(np.nanmax(np.abs(v))), 1e-6)
            ax.pcolormesh(xs, ys, v, cmap=cmap, vmin=-lim, vmax=lim, shading="auto")
            if np.nanmin(v) < 0 < np.nanmax(v):
                ax.contour(xs, ys, v, levels=[0.0], colors="k", linestyles="--", linewidths=1.2)
            d = panel.get("delta")
            if d is not None and math.isfinite(d) and np.nanmin(v) < d < np.nanmax(v):
                ax.contour(xs, ys, v, levels=[d], colors="k", linestyles="-", linewidths=1.8)
        elif panel.get("labels") is not None:
            lab = panel["labels"]
            fixed = slices.fixed_values(system, spec)
            near = np.ones(len(lab.t), dtype=bool)
            sb = system.state_bounds.numpy()
            for name, value in fixed.items():
                k = system.state_names.index(name)
                near &= np.abs(lab.x[:, k] - value) <= 0.05 * (sb[k, 1] - sb[k, 0])
            lim = max(float(np.abs(lab.v[near]).max()) if near.any() else 1.0, 1e-6)
            ax.scatter(lab.x[near, i], lab.x[near, j], c=lab.v[near], cmap=cmap, vmin=-lim, vmax=lim, s=4)
        if g is not None and np.nanmin(g) < 0 < np.nanmax(g):
            ax.contour(xs, ys, g, levels=[0.0], colors="gold", linewidths=1.8)
        ax.set_xlim(xs[0], xs[-1])
        ax.set_ylim(ys[0], ys[-1])
        ax.set_title(panel["title"], fontsize=10)
        ax.set_xlabel(_label(system, xdim))
    axes[0][0].set_ylabel(_label(system, ydim))
    handles = [Line2D([], [], color="k", ls="--", label="learned (V = 0)"),
               Line2D([], [], color="k", ls="-", lw=1.8, label="verified (V = delta)"),
               Line2D([], [], color="gold", lw=1.8, label="ground truth")]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(fig, out)
