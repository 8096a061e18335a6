"""The paper's Table II: the proposed method against vanilla DeepReach, MPC distillation and a neural CBF.

Every method gets the case's network and the same number of training steps (pretrain + curriculum +
finetune of the config): vanilla DeepReach spends them all on the residual with the time curriculum and
no labels; MPC distillation on a supervised fit over the whole window to a denser MPC label set
(``compare.distill_states`` initial states); the neural CBF on its barrier loss, with the states of the
case's label set whose full-horizon MPC label is above 0 as its safe samples. Value functions are
verified by the same ``verify``; the CBF's set {h > 0} cannot be (it is not a value function), so its
learned volume is reported as the paper does, and beside it, for every method, how often its own safe
controller fails from uniform states of its own learned set (``rollout_failure_rate``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

import torch

from reachcli import rng
from reachcli.config import Config
from reachcli.errors import ArgumentError, ReachError
from reachcli.method import cbf
from reachcli.method import verify as ver
from reachcli.method.certificate import table_fields
from reachcli.method.model import ModelConfig
from reachcli.method.train import TrainState
from reachcli.run import graph, runner
from reachcli.run.artifacts import provenance, read_json, read_labels, write_json
from reachcli.run.case import CaseSpec, find_config, read_case
from reachcli.run.checkpoint import load_checkpoint, partial_path, restore, save_checkpoint, train_state
from reachcli.run.files import exclusive_scope, write_bytes
from reachcli.run.files import prepare as files_prepare
from reachcli.run.graph import output
from reachcli.run.load import load_value_function
from reachcli.run.stages.common import build_system, resolve_device, run_context
from systems.base import System

METHODS = ("proposed", "vanilla", "distillation", "neural_cbf")
NEEDS = {"proposed": ("verify",), "neural_cbf": ("bootstrap",)}  # the case's stages a row reads
BASELINES = {"vanilla": "curriculum", "distillation": "pretrain"}  # the checkpoint each one verifies


def budget(cfg: Config) -> int:
    """The training steps every method gets: the proposed method's pretrain + curriculum + finetune."""
    return cfg.pretrain.steps + cfg.curriculum.steps + cfg.finetune.steps


def overrides(method: str, cfg: Config) -> list[str]:
    """The ``--set`` items that make a method's config from the case's."""
    n = budget(cfg)
    if method == "vanilla":
        return ["curriculum.use_data=false", "curriculum.refine=false", "pretrain.steps=0", "finetune.steps=0",
                f"curriculum.steps={n}"]
    if method == "distillation":
        return [f"pretrain.steps={n}", f"mpc.num_states={cfg.compare.distill_states}"]
    return []


def _failure_rate(system, vf, cfg: Config, g: torch.Generator, device) -> tuple[float | None, int]:
    """The share of ``compare.rollout_samples`` uniform states inside {V > 0} (the method's own learned set) whose
    own safe-controller rollout over [0, T] fails; None when the learned set is (nearly) empty."""
    n = cfg.compare.rollout_samples
    x, _ = ver.sample_in_set(system, vf, 0.0, n, cfg.verify, g, device)
    if x is None:
        return None, 0
    return float(ver.violations(system, vf, x, cfg.verify).double().mean()), n


def _value_row(method: str, cfg: Config, model: Path, report: dict, seconds: float, device, g) -> dict:
    system = build_system(cfg)
    vf = load_value_function(model, device=device)
    rate, n = _failure_rate(system, vf, cfg, g, device)
    first = next(iter(report["slices"].values()), None)
    fields = table_fields(report)  # a failed guarantee has no recovered volume: the row says why instead
    fields.pop("fp_rate")
    return {"method": method, "learned_volume": report["learned_volume"], **fields,
            "mse": (report.get("ground_truth") or {}).get("mse"),
            "rollout_failure_rate": rate, "rollout_samples": n, "train_seconds": seconds,
            "slice_learned": first["learned_volume"] if first else None, "model": str(model),
            "config_digest": cfg.digest(), "trained_commit": load_checkpoint(model).get("commit")}


def _barrier_omega(cfg: Config) -> float:
    """The barrier's SIREN omega: ``compare.cbf_omega``, else the case's network's."""
    return cfg.model.omega if cfg.compare.cbf_omega is None else cfg.compare.cbf_omega


def _barrier(cfg: Config, system, device) -> cbf.BarrierNetwork:
    """The CBF's network: the case's shape (omega: ``compare.cbf_omega`` where set), output scale 1 (h is not a
    value in metres of l)."""
    mc = cfg.model
    return cbf.BarrierNetwork(system, ModelConfig(width=mc.width, hidden_layers=mc.hidden_layers,
                                                  omega=_barrier_omega(cfg),
                                                  output_scale=1.0, drop_inputs=list(mc.drop_inputs))).to(device)


def _cbf_settings(cfg: Config) -> dict:
    """What a trained barrier depends on beyond the case's labels: a ``cbf.pt`` with other settings is retrained."""
    mc = cfg.model
    return {"width": mc.width, "hidden_layers": mc.hidden_layers, "omega": _barrier_omega(cfg),
            "steps": budget(cfg), "lr": cfg.compare.cbf_lr, "alpha": cfg.compare.cbf_alpha,
            "batch": cfg.train.data_points, "seed": cfg.seed}


def _train_barrier(cfg: Config, system, model, safe: torch.Tensor, settings: dict, out: Path, device, log) -> float:
    """Train the barrier through the one training loop, checkpointing (the value network's format, with
    ``network: barrier`` and the settings) to ``out``'s partial every ``train.checkpoint_every`` steps, at the end
    and on SIGINT/SIGTERM; a partial run with the same settings is resumed. The finished partial becomes ``out``.
    Returns the training seconds over all resumes."""
    partial = partial_path(out)
    train_g = rng.generator(device, rng.stream_seed(cfg.seed, 5001))  # apart from g: a reuse sees the same g
    opt = cbf.make_optimizer(model, cfg.compare.cbf_lr)
    state = TrainState(phase="neural_cbf")
    if partial.exists():
        ck = _barrier_checkpoint(partial)
        if ck is not None and ck.get("settings") == settings:
            restore(ck, model, opt, None, train_g)
            state = train_state(ck)
            log(f"neural_cbf: resuming the interrupted run {partial} at step {state.step}")
        else:
            log(f"neural_cbf: {partial} has other settings ({(ck or {}).get('settings')}): starting again")
    digest = _digest(settings)

    def save(model_, opt_, sched_, st: TrainState, gen_) -> None:
        save_checkpoint(partial, model_, opt_, sched_, st, gen_, cfg, system, digest,
                        extra={"network": "barrier", "settings": settings})

    ctx = run_context(cfg.train.checkpoint_every, save,
                      lambda where: f"kept {partial} {where}; the same command resumes from it")
    cbf.train_cbf(system, model, safe, budget(cfg), lr=cfg.compare.cbf_lr, batch=cfg.train.data_points,
                  generator=train_g, device=device, alpha=cfg.compare.cbf_alpha, opt=opt, state=state, ctx=ctx)
    partial.replace(out)
    return state.seconds


def _digest(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def _barrier_checkpoint(path: Path) -> dict | None:
    """A barrier's checkpoint (None for a file of an older format, which is then trained again)."""
    try:
        ck = load_checkpoint(path)
    except ReachError:
        return None
    return ck if ck.get("network") == "barrier" else None


def cbf_refusal(system: System) -> str | None:
    """Why the neural CBF row does not apply to ``system`` (None where it does: an avoid problem, no disturbance)."""
    if system.mode != "avoid":
        return f"a CBF is an avoid construct; {system.name} is a {system.mode} problem"
    if system.disturbance_dim:
        return f"{system.name} is a game (it has a disturbance); the neural CBF is trained and judged without one"
    return None


def _cbf_row(cfg: Config, base: Path, d: Path, device, g, log) -> dict:
    """Train the barrier on the case's labels (safe: full-horizon MPC labels above 0), then judge {h > 0}."""
    system = build_system(cfg)
    if (why := cbf_refusal(system)) is not None:
        raise ReachError(f"compare: {why}")
    labels = read_labels(base / output("bootstrap"), system)
    t, v = torch.as_tensor(labels.t), torch.as_tensor(labels.v)
    safe = torch.as_tensor(labels.x)[(v > 0) & (t <= 0.1 * float(system.horizon))].to(device)
    if safe.shape[0] < 10:
        raise ReachError(f"{base / output('bootstrap')}: fewer than 10 full-horizon labels above 0 for the CBF")
    torch.manual_seed(cfg.seed)
    model = _barrier(cfg, system, device)
    settings = _cbf_settings(cfg)
    path = d / "cbf.pt"
    with exclusive_scope():  # one process trains it: a second one stops here, naming the first
        files_prepare(path)
        old = _barrier_checkpoint(path) if path.exists() else None
        if old is not None and old.get("settings") == settings:
            model.load_state_dict(old["model"])  # trained before with these settings: reuse, as the other methods
            seconds = float(old["seconds"])
        else:
            if old is not None:
                log(f"neural_cbf: {path} was trained with other settings ({old.get('settings')}): training again")
            elif path.exists():
                log(f"neural_cbf: {path} is not a barrier checkpoint of this version: training again")
            seconds = _train_barrier(cfg, system, model, safe, settings, path, device, log)
    vf = cbf.CBFValueFunction(model)
    vols = ver.volumes(system, vf, ver.Verified("empty"), cfg.verify.volume_samples, g, device)
    rate, n = _failure_rate(system, vf, cfg, g, device)
    first = next(iter(cfg.verify.slices.items()), None)
    sl = ver.volumes(system, vf, ver.Verified("empty"), cfg.verify.volume_samples, g, device, first[1]) \
        if first else None
    log(f"neural_cbf: learned volume {100 * vols['learned_volume']:.2f}% in {seconds:.0f} s")
    return {"method": "neural_cbf", "learned_volume": vols["learned_volume"], "recovered_volume": None,
            "verified_set": None, "delta": None, "mse": None, "recovered_of_true": None,
            "rollout_failure_rate": rate, "rollout_samples": n,
            "train_seconds": seconds, "slice_learned": sl["learned_volume"] if sl else None,
            "slice_recovered": None, "model": str(path), "config_digest": cfg.digest()}


def _merge(path: Path, rows: list[dict], cfg: Config) -> list[dict]:
    """This call's rows, with the other methods' rows of an earlier table of the same case, seed and budget kept
    (``--method X`` updates X's row), in :data:`METHODS` order."""
    mine = {r["method"]: r for r in rows}
    if path.exists():
        old = read_json(path)
        if (old.get("system"), old.get("seed"), old.get("budget_steps")) == (cfg.system, cfg.seed, budget(cfg)):
            mine = {**{r["method"]: r for r in old.get("rows", [])}, **mine}
    return [mine[m] for m in METHODS if m in mine]


def compare(make_config: Callable[[list[str]], Config], base: str | Path, methods: list[str] | None = None,
            log=print, case: CaseSpec | None = None) -> dict:
    """Make each method's model under ``base/compare/<method>`` (a walk of the stage graph with the method's
    overrides, remaking only what is stale), verify it, and write Table II to ``base/compare.json`` and
    ``base/compare.md`` (the rows of methods not run this time kept from an earlier table of the same case, seed
    and budget). The proposed method is the case's own pipeline in ``base``, made first where it is missing."""
    base = Path(base)
    case = case or CaseSpec()
    names = list(methods or METHODS)
    bad = [m for m in names if m not in METHODS]
    if bad:
        raise ArgumentError("methods", f"{bad}: expected some of {list(METHODS)}")
    cfg = make_config([])
    system = build_system(cfg)
    not_run = {}
    if (why := cbf_refusal(system)) is not None and "neural_cbf" in names and methods is None:
        names.remove("neural_cbf")  # as in the paper: no CBF row for a reach problem (nor for a game); the table says
        not_run["neural_cbf"] = why
    device = resolve_device(cfg.device)
    truth = graph.has_truth(cfg, case)
    needs = [s for name in names for s in NEEDS.get(name, ())] + (["ground-truth"] if truth else [])
    runner.run(cfg, case, base, list(dict.fromkeys(needs)), log=log)  # what the rows read of the case's pipeline
    gt = base / output("ground-truth") if truth else None
    rows = []
    for name in names:
        # one stream per method: a row does not depend on which other methods this call runs
        g = rng.generator(device, rng.stream_seed(cfg.seed, 5000 + 10 * METHODS.index(name)))
        d = base / "compare" / name
        d.mkdir(parents=True, exist_ok=True)
        if name == "proposed":
            secs = sum(float(load_checkpoint(base / output(s)).get("seconds", 0.0))
                       for s in ("pretrain", "curriculum", "finetune") if (base / output(s)).exists())
            rows.append(_value_row(name, cfg, base / output(graph.model_stage(cfg)), read_json(base / output("verify")),
                                   secs, device, g))
        elif name == "neural_cbf":
            rows.append(_cbf_row(cfg, base, d, device, g, log))
        else:
            mc = make_config(overrides(name, cfg))
            runner.run(mc, case, d, ["verify"], model=BASELINES[name], log=log,
                      shared={"ground-truth": gt} if gt is not None else {})
            model = d / output(BASELINES[name])
            rows.append(_value_row(name, mc, model, read_json(d / output("verify")),
                                   float(load_checkpoint(model).get("seconds", 0.0)), device, g))
    merged = _merge(base / "compare.json", rows, cfg)
    table = {**provenance(cfg, "compare", [r["model"] for r in merged]), "budget_steps": budget(cfg),
             "slice": next(iter(cfg.verify.slices), None), "rows": merged, **({"not_run": not_run} if not_run else {})}
    if gt is not None and cfg.verify.slices and (base / output("bootstrap")).exists():
        table["figure"] = str(figure(cfg, base, table, gt, base / "plots" / "compare_fig3.png", case))
    write_json(base / "compare.json", table)
    write_bytes(base / "compare.md", (format_table(table) + "\n").encode())
    return table


def figure(cfg: Config, base: Path, table: dict, gt: Path, out: Path, case: CaseSpec | None = None) -> Path:
    """The paper's Fig. 3: the first slice of the config for the truth, the MPC data and every method (with the
    case's ``plot.obstacles``)."""
    from reachcli.run import plots

    system = build_system(cfg)
    name, spec = next(iter(cfg.verify.slices.items()))
    free = [s for s in system.state_names if s not in spec]
    panels = [{"title": "ground truth", "vf": load_value_function(gt)},
              {"title": "MPC data", "labels": read_labels(base / output("bootstrap"), system)}]
    for r in table["rows"]:
        if r["method"] == "neural_cbf":
            model = _barrier(cfg, system, "cpu")
            model.load_state_dict(load_checkpoint(r["model"])["model"])
            panels.append({"title": "neural CBF (h = 0)", "vf": cbf.CBFValueFunction(model)})
        else:
            panels.append({"title": r["method"], "vf": load_value_function(r["model"]), "delta": r["delta"]})
    files_prepare(out)
    _, circles = (case or CaseSpec()).scenery(system, free[0], free[1])
    return plots.plot_panels(system, panels, out, free[0], free[1], spec, load_value_function(gt),
                             title=f"{system.name}: slice {name}, t = 0", obstacles=circles)


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.2f}%"


def _recovered(r: dict) -> str:
    """The recovered volume, and with a ground truth its share of the true set (the paper's unit for pubsub)."""
    if r.get("not_verified"):
        return f"not verified ({r['not_verified']})"
    of_true = r.get("recovered_of_true")  # absent from tables written before it was a column
    return _pct(r["recovered_volume"]) + (f" ({_pct(of_true)} of the true set)" if of_true is not None else "")


def format_table(table: dict) -> str:
    """Table II as markdown: learned and recovered volumes, MSE, own-controller failures, training time."""
    sl = table.get("slice")
    head = ["method", "learned", "recovered", *([f"{sl} learned / recovered"] if sl else []), "MSE",
            "own-controller failures", "train s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table["rows"]:
        mse = "-" if r["mse"] is None else f"{r['mse']:.4f}"
        cells = [r["method"], _pct(r["learned_volume"]), _recovered(r),
                 *([f"{_pct(r['slice_learned'])} / {_pct(r['slice_recovered'])}"] if sl else []), mse,
                 _pct(r["rollout_failure_rate"]), f"{r['train_seconds']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [f"\n{name}: not run: {why}" for name, why in table.get("not_run", {}).items()]
    return "\n".join(lines)


def _paper(case: str) -> dict[str, str]:
    """The paper's Table II row texts of a case, from its file's ``case.paper.compare`` (none for an unknown case)."""
    try:
        return read_case(find_config(case)).paper.compare
    except ReachError:
        return {}


def gather(root: str | Path, profile: str) -> str:
    """Every case's ``compare.json`` under ``root/<case>/<profile>`` in one markdown table, the paper's beside."""
    root = Path(root)
    lines = ["| case | method | learned | recovered | MSE | own-controller failures | train s | the paper |",
             "|---|---|---|---|---|---|---|---|"]
    found = sorted(root.glob(f"*/{profile}/compare.json"))
    if not found:
        raise ReachError(f"{root}/*/{profile}/compare.json: none yet (run reach compare for a case first)")
    for path in found:
        table = read_json(path)
        case = path.parent.parent.name
        for r in table["rows"]:
            mse = "-" if r["mse"] is None else f"{r['mse']:.4f}"
            lines.append(f"| {case} | {r['method']} | {_pct(r['learned_volume'])} | {_recovered(r)} | "
                         f"{mse} | {_pct(r['rollout_failure_rate'])} | {r['train_seconds']:.0f} | "
                         f"{_paper(case).get(r['method'], '')} |")
    return "\n".join(lines)
