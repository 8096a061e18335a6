"""Figures: value slices with learned, verified and true safe-set contours (the paper's Fig. 3), and
training curves from the metrics logs. PNG files, readable axes, units and legends.

Every x-y slice also shows the problem's own sets, computed from the system's ``boundary`` (l) and
``obstacle`` (g) on the slice's states (:func:`set_functions`): the target {l < 0} (reach, reach_avoid),
the obstacle {g < 0} (reach_avoid) and the failure set {l < 0} (avoid), so a user's system gets them
without a hook. What a case draws beside them (a map under the slice, circles on it) is its ``case.plot``'s
``background`` and ``obstacles`` (:meth:`reachcli.run.case.CaseSpec.scenery`), given here as arguments."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from reachcli import slices  # noqa: E402
from reachcli.method.rollout import policy_rollout  # noqa: E402
from reachcli.run.files import atomic_buffer  # noqa: E402
from systems.base import System  # noqa: E402

Disc = tuple[float, float, float]  # centre x, centre y, radius on a slice's two axes
# how each set of the problem is filled (under the contours of V) and outlined
SET_STYLE = {
    "target": {"facecolor": "#9be39b", "edgecolor": "forestgreen", "hatch": None, "alpha": 0.6},
    "obstacle": {"facecolor": "0.55", "edgecolor": "0.15", "hatch": "///", "alpha": 0.6},
    "failure": {"facecolor": "0.55", "edgecolor": "0.15", "hatch": "xx", "alpha": 0.45},
}


def _label(system: System, name: str) -> str:
    unit = system.unit(name)
    return f"{name} [{unit}]" if unit else name


def _equal_aspect(system: System, xdim: str, ydim: str) -> bool:
    """Both axes in one unit (x, y in metres): draw them to one scale, so a disc looks like one."""
    return bool(system.unit(xdim)) and system.unit(xdim) == system.unit(ydim)


def mode_words(system: System) -> dict[str, str]:
    """What the contours of V are called in the system's mode, for legends and titles: ``learned`` (V = 0),
    ``truth`` (the ground truth's V = 0), ``verified`` (the verified set) and ``line`` (a title line saying what
    {V < 0} or {V > 0} is, and for a game that the disturbance plays against the control)."""
    if system.mode == "avoid":
        phrase, line = "BRT boundary", "avoid: safe set V > 0, BRT V < 0"
    elif system.mode == "reach":
        phrase, line = "BRT boundary of the target", "reach: BRT of the target V < 0"
    else:
        phrase, line = "reach-avoid set boundary", "reach-avoid: V < 0 reaches the target, never touching the obstacle"
    if system.disturbance_dim:
        line += f"; game: {', '.join(system.disturbance_names)} opposes {', '.join(system.control_names)}"
    return {"learned": f"learned {phrase} (V = 0)", "truth": f"ground-truth {phrase}",
            "verified": f"verified {system.good_set} set", "line": line}


def set_functions(system: System, states: torch.Tensor) -> dict[str, np.ndarray]:
    """The problem's sets on states ``[N, n]``, each as the function negative inside it: ``target`` l (reach,
    reach_avoid), ``obstacle`` g (reach_avoid), ``failure`` l (avoid)."""
    with torch.no_grad():
        lx = system.boundary(states).detach().cpu().numpy()
        if system.mode == "avoid":
            return {"failure": lx}
        out = {"target": lx}
        if system.mode == "reach_avoid":
            out["obstacle"] = system.obstacle(states).detach().cpu().numpy()
    return out


def set_masks(system: System, states: torch.Tensor) -> dict[str, np.ndarray]:
    """:func:`set_functions` as boolean masks (True inside the set): what a slice fills."""
    return {name: f < 0 for name, f in set_functions(system, states).items()}


def set_label(name: str, collision: bool = False) -> str:
    """A set's legend entry; an avoid problem's failure set is a collision set where the system draws obstacles."""
    if name == "failure":
        return ("collision set" if collision else "failure set") + " (l < 0)"
    return {"target": "target (l < 0)", "obstacle": "obstacle (g < 0)"}[name]


def _same_disc(mask: np.ndarray, xs: np.ndarray, ys: np.ndarray, circle: tuple[float, float, float]) -> bool:
    """Whether a circle of the case's obstacles is the set ``mask`` already shows: they differ at most on the grid cells
    within 1.5 spacings of the circle's edge."""
    cx, cy, r = circle
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    dist = np.hypot(X - cx, Y - cy)
    spacing = max(abs(xs[1] - xs[0]), abs(ys[1] - ys[0]))
    return not ((mask ^ (dist < r)) & (np.abs(dist - r) > 1.5 * spacing)).any()


def draw_sets(ax, system: System, xs: np.ndarray, ys: np.ndarray, states: torch.Tensor,
              circles: Sequence[Disc] = (), walls: bool = False) -> list:
    """Fill and outline the problem's sets (:func:`set_functions`) on a slice; draw the ``circles`` (centre x,
    centre y, radius: the case's obstacles) that are not one of them already (a circle that matches a set's mask
    up to the grid cells at its edge is that set, drawn once). ``walls``: l = 0 is drawn as the map's walls, so
    the failure set is filled only. Returns the legend handles of what appears on the slice."""
    funcs = {k: f.reshape(len(ys), len(xs)) for k, f in set_functions(system, states).items()}
    handles, shown = [], []
    for name, f in funcs.items():
        inside = f < 0
        if not inside.any():
            continue
        st = SET_STYLE[name]
        ax.contourf(xs, ys, f, levels=[float(np.nanmin(f)), 0.0], colors=[st["facecolor"]], alpha=st["alpha"],
                    hatches=[st["hatch"]], zorder=1.5)
        if not (walls and name == "failure") and np.nanmax(f) > 0:
            ax.contour(xs, ys, f, levels=[0.0], colors=[st["edgecolor"]], linewidths=1.3, zorder=2.5)
        handles.append(Patch(label=set_label(name, bool(circles)), **st))
        shown.append(inside)
    extra = [c for c in circles if not any(_same_disc(m, xs, ys, c) for m in shown)]
    for cx, cy, r in extra:
        ax.add_patch(plt.Circle((cx, cy), r, facecolor="0.35", edgecolor="k", alpha=0.8, zorder=3))
    if extra:
        handles.append(Line2D([], [], marker="o", ls="", color="0.35", markersize=9, label="obstacle"))
    return handles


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
               rollouts: int = 0, rollout_dt: float = 0.0025, integrator: str = "euler", *, background=None,
               obstacles: Sequence[Disc] = ()) -> Path:
    """Heat map of V(x, t) with the learned boundary (dashed), the verified set (solid), the truth and the
    problem's sets (:func:`draw_sets`), as a PNG; the figure is :func:`slice_figure`'s."""
    return _save(slice_figure(system, vf, xdim, ydim, spec, delta, truth, labels, title, t, rollouts, rollout_dt,
                              integrator, background=background, obstacles=obstacles), out)


def slice_figure(system: System, vf, xdim: str, ydim: str, spec: dict, delta: float | None = None, truth=None,
                 labels=None, title: str = "", t: float = 0.0, rollouts: int = 0, rollout_dt: float = 0.0025,
                 integrator: str = "euler", n: int = 201, *, background=None, obstacles: Sequence[Disc] = ()):
    """The figure of :func:`plot_slice` (not saved; the caller closes it), on an ``n`` x ``n`` grid, over
    ``background`` (``(image [H, W], extent (left, right, bottom, top))``, a map whose walls are l = 0) with the
    circles ``obstacles`` (:func:`draw_sets`).

    The legend (below the axes) and the title's second line say what the contours are in the system's mode
    (:func:`mode_words`). ``rollouts`` > 0 draws that many trajectories of the learned safe policy, started on
    the slice inside the verified set (the learned set without a delta), projected onto the two axes; each is
    verify's closed loop (:func:`reachcli.method.rollout.policy_rollout` at the verify's dt and integrator).
    """
    i, j = system.state_names.index(xdim), system.state_names.index(ydim)
    xs, ys, states = slice_grid(system, i, j, spec, n)
    tt = torch.full((states.shape[0],), t)
    v = vf.value(tt, states).detach().cpu().numpy().reshape(len(ys), len(xs))
    words = mode_words(system)
    fig, ax = plt.subplots(figsize=(6.4, 6.0), constrained_layout=True)
    lim = max(abs(float(np.nanmin(v))), abs(float(np.nanmax(v))), 1e-6)
    cmap = "RdBu" if system.sign > 0 else "RdBu_r"  # blue is the good side
    im = ax.pcolormesh(xs, ys, v, cmap=cmap, vmin=-lim, vmax=lim, shading="auto")
    fig.colorbar(im, ax=ax, label=f"learned V(x, t={t:g})")
    handles = []
    if np.nanmin(v) < 0 < np.nanmax(v):
        ax.contour(xs, ys, v, levels=[0.0], colors="k", linestyles="--", linewidths=1.5, zorder=3)
    handles.append(Line2D([], [], color="k", ls="--", label=words["learned"]))
    has_delta = delta is not None and math.isfinite(delta)
    if has_delta and np.nanmin(v) < delta < np.nanmax(v):
        ax.contour(xs, ys, v, levels=[delta], colors="k", linestyles="-", linewidths=2.0, zorder=3)
        handles.append(Line2D([], [], color="k", ls="-", lw=2, label=f"{words['verified']} (V = delta = {delta:.3g})"))
    if truth is not None:
        g = truth.value(tt.double(), states.double()).detach().cpu().numpy().reshape(len(ys), len(xs))
        if np.nanmin(g) < 0 < np.nanmax(g):
            ax.contour(xs, ys, g, levels=[0.0], colors="gold", linestyles="-", linewidths=2.0, zorder=3)
        handles.append(Line2D([], [], color="gold", lw=2, label=words["truth"]))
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
    if background is not None:  # a map (the F1TENTH track): drawn under the slice, its walls (l = 0) in brown
        img, extent = background
        ax.imshow(img, origin="lower", extent=extent, cmap="gray", alpha=0.35, zorder=0.5)
        lx = system.boundary(states).detach().cpu().numpy().reshape(len(ys), len(xs))
        if np.nanmin(lx) < 0 < np.nanmax(lx):
            ax.contour(xs, ys, lx, levels=[0.0], colors="saddlebrown", linewidths=1.2)
        handles.append(Line2D([], [], color="saddlebrown", lw=1.2, label="track walls (l = 0)"))
    handles += draw_sets(ax, system, xs, ys, states, obstacles, walls=background is not None)
    ax.set_xlim(xs[0], xs[-1])
    ax.set_ylim(ys[0], ys[-1])
    if _equal_aspect(system, xdim, ydim):
        ax.set_aspect("equal", adjustable="box")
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
                       s=6, edgecolors="0.3", linewidths=0.2, zorder=3.5)
            handles.append(Line2D([], [], marker="o", ls="", color="0.5", label=f"labels near the slice ({near.sum()})",
                                  markersize=4))
    fixed_txt = slices.describe(spec) if len(spec) <= 4 else f"{len(spec)} states set"
    ax.set_xlabel(_label(system, xdim))
    ax.set_ylabel(_label(system, ydim))
    head = title or f"{system.name}: V at t = {t:g}" + (f", {fixed_txt}" if fixed_txt else "")
    ax.set_title(f"{head}\n{words['line']}", fontsize=9.5)
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=8, framealpha=0.85)
    return fig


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
                truth=None, title: str = "", obstacles: Sequence[Disc] = ()) -> Path:
    """The paper's Fig. 3: one slice per method side by side. Each panel is ``{"title", "vf", "delta"}`` (a value
    function: its V = 0 dashed, its verified level solid) or ``{"title", "labels"}`` (a label set near the slice);
    the truth's boundary in gold and the problem's sets with the circles ``obstacles`` (:func:`draw_sets`) on every
    panel; the legend and the title's last line in the mode's words (:func:`mode_words`)."""
    i, j = system.state_names.index(xdim), system.state_names.index(ydim)
    xs, ys, states = slice_grid(system, i, j, spec)
    tt = torch.zeros(states.shape[0])
    g = truth.value(tt.double(), states.double()).detach().cpu().numpy().reshape(len(ys), len(xs)) \
        if truth is not None else None
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.4), constrained_layout=True,
                             squeeze=False)
    cmap = "RdBu" if system.sign > 0 else "RdBu_r"
    words, sets = mode_words(system), []
    for ax, panel in zip(axes[0], panels, strict=True):
        if panel.get("vf") is not None:
            v = panel["vf"].value(tt, states).detach().cpu().numpy().reshape(len(ys), len(xs))
            lim = max(float(np.nanmax(np.abs(v))), 1e-6)
            ax.pcolormesh(xs, ys, v, cmap=cmap, vmin=-lim, vmax=lim, shading="auto")
            if np.nanmin(v) < 0 < np.nanmax(v):
                ax.contour(xs, ys, v, levels=[0.0], colors="k", linestyles="--", linewidths=1.2, zorder=3)
            d = panel.get("delta")
            if d is not None and math.isfinite(d) and np.nanmin(v) < d < np.nanmax(v):
                ax.contour(xs, ys, v, levels=[d], colors="k", linestyles="-", linewidths=1.8, zorder=3)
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
            ax.contour(xs, ys, g, levels=[0.0], colors="gold", linewidths=1.8, zorder=3)
        sets = draw_sets(ax, system, xs, ys, states, obstacles)
        ax.set_xlim(xs[0], xs[-1])
        ax.set_ylim(ys[0], ys[-1])
        if _equal_aspect(system, xdim, ydim):
            ax.set_aspect("equal", adjustable="box")
        ax.set_title(panel["title"], fontsize=10)
        ax.set_xlabel(_label(system, xdim))
    axes[0][0].set_ylabel(_label(system, ydim))
    handles = [Line2D([], [], color="k", ls="--", label=words["learned"]),
               Line2D([], [], color="k", ls="-", lw=1.8, label=f"{words['verified']} (V = delta)"),
               Line2D([], [], color="gold", lw=1.8, label=words["truth"]), *sets]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8)
    fig.suptitle(f"{title}\n{words['line']}" if title else words["line"], fontsize=10)
    return _save(fig, out)
