"""Stages: ``(config, input paths, output path) -> output path``; each validates, writes atomically.

The CLI is a thin layer over these functions; tests call them directly.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from reachcli import groundtruth as gt
from reachcli import mpc
from reachcli.artifacts import LabelSet, check_system, provenance, read_labels, runtime, write_groundtruth, write_labels
from reachcli.bootstrap import bootstrap_labels
from reachcli.config import Config
from reachcli.errors import ReachError
from reachcli.progress import bar
from systems import get_system
from systems.base import System


def build_system(config: Config) -> System:
    try:
        return get_system(config.system, config.system_params)
    except ValueError as e:
        raise ReachError(str(e)) from e


def resolve_device(name: str) -> torch.device:
    """``cpu`` or ``cuda[:i]``; asking for CUDA where there is none is a clear error."""
    if name != "cpu" and not name.startswith("cuda"):
        raise ReachError(f"--device {name!r}: expected cpu or cuda")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ReachError(f"--device {name}: CUDA is not available on this machine")
    return torch.device(name)


def system_attrs(system: System) -> dict:
    d = system.describe()
    return {
        "system_name": system.name,
        "system_params": d["params"],
        "state_names": list(system.state_names),
        "control_names": list(system.control_names),
        "horizon": float(system.horizon),
        "mode": system.mode,
    }


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``'i/n'`` -> (i, n); ``None`` -> None. Bad forms are one-line errors naming --shard."""
    if text is None or text == "":
        return None
    try:
        i, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise ReachError(f"--shard {text!r}: expected i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise ReachError(f"--shard {text}: the index must be in 0..n-1 (got {i} of {n})")
    return i, n


def gen_mpc(config: Config, out: str | Path, shard: tuple[int, int] | None = None,
            value_fn=None, t_switch: float | None = None, parents: list | None = None) -> Path:
    """Alg. 1: MPC labels ``(t, x, V)`` with their optimal trajectories; shard i of n if asked."""
    system = build_system(config)
    device = resolve_device(config.device)
    cfg = config.mpc
    mpc.validate(cfg)
    mpc.noise_std(system, cfg)
    batches = mpc.shard_batches(cfg, shard) if shard else range(mpc.num_batches(cfg))
    total = sum(min(cfg.batch_size, cfg.num_states - b * cfg.batch_size) for b in batches)
    done = [0]
    start = time.perf_counter()
    with bar("gen-mpc", total) as pb:
        def on_progress(n: int) -> None:
            done[0] += n
            rate = done[0] / max(time.perf_counter() - start, 1e-9)
            pb.update(done[0], states_per_s=f"{rate:,.0f}")

        res = mpc.generate(system, cfg, config.seed, device, batches, value_fn, t_switch,
                           on_progress=on_progress)
    attrs = {
        **provenance(config, "gen-mpc", parents),
        **system_attrs(system),
        "dt": cfg.dt,
        "mpc": {**config.to_dict()["mpc"], "noise_std": mpc.noise_std(system, cfg)},
        "num_states": int(len(res["t"])),
        "shard": f"{shard[0]}/{shard[1]}" if shard else "",
        "batches": [batches.start, batches.stop],
        "seconds": float(res["seconds"]),
        "device": str(device),
    }
    labels = LabelSet(t=res["t"], x=res["x"], v=res["v"], attrs=attrs, traj_x=res["traj_x"],
                      traj_u=res["traj_u"], traj_t0=res["traj_t0"])
    return write_labels(out, labels)


def bootstrap(config: Config, inp: str | Path, out: str | Path) -> Path:
    """Remark 2: labels along each optimal trajectory of a gen-mpc label set."""
    system = build_system(config)
    src = read_labels(inp, system)
    if not src.has_trajectories or src.traj_t0 is None:
        raise ReachError(f"{inp}: the label set carries no trajectories to bootstrap (make it with gen-mpc)")
    dt = float(src.attrs.get("dt"))
    cfg = config.bootstrap
    start = time.perf_counter()
    t, x, v = bootstrap_labels(system, src.traj_x, src.traj_t0, dt, cfg.keep_initial, cfg.box_margin)
    attrs = {
        **provenance(config, "bootstrap", [inp]),
        **system_attrs(system),
        "dt": dt,
        "mpc": src.attrs.get("mpc"),
        "num_states": int(src.attrs.get("num_states", len(src))),
        "bootstrap": config.to_dict()["bootstrap"],
        "parent_config_digest": src.attrs.get("config_digest"),
        "shard": "",
        "seconds": time.perf_counter() - start,
    }
    return write_labels(out, LabelSet(t=t, x=x, v=v, attrs=attrs))


def ground_truth(config: Config, out: str | Path) -> Path:
    """Grid HJB-VI solution (up to 4 dimensions), or the exact solution by decomposition into 2-D pairs."""
    from reachcli import decomposition as dcp

    system = build_system(config)
    device = resolve_device(config.device)
    cfg = config.ground_truth
    if cfg.dtype not in ("float32", "float64"):
        raise ReachError("config key 'ground_truth.dtype' must be float32 or float64")
    if cfg.store not in ("box", "full"):
        raise ReachError("config key 'ground_truth.store' must be box or full")
    if cfg.method not in ("auto", "grid", "decomposition"):
        raise ReachError("config key 'ground_truth.method' must be auto, grid or decomposition")
    has_dec = dcp.decomposition_of(system) is not None
    method = ("decomposition" if has_dec else "grid") if cfg.method == "auto" else cfg.method
    if method == "grid" and system.state_dim > 4:
        why = "use ground_truth.method: decomposition" if has_dec else "it has no decomposition either"
        raise ReachError(f"ground-truth: {system.name} has {system.state_dim} dimensions, the grid solver handles "
                         f"up to 4, and {why}; there is no grid answer for it")
    dtype = getattr(torch, cfg.dtype)
    with bar("ground-truth", float(system.horizon)) as pb:
        def on_step(s: float, steps: int) -> None:
            if steps % 10 == 0:
                pb.update(round(s, 4), steps=steps, time_to_go=f"{s:.3f}s")

        if method == "decomposition":
            axes, times, values, stats, dec = dcp.solve_pairs(system, cfg, device, dtype, on_step)
        else:
            grid = gt.make_grid(system, cfg, device, dtype)
            times, values, stats = gt.solve(system, grid, cfg, on_step)
            axes = [a.cpu().numpy().astype(np.float64) for a in grid.axes]
    attrs = {
        **provenance(config, "ground-truth"),
        **system_attrs(system),
        "ground_truth": config.to_dict()["ground_truth"],
        "solver": stats,
        "device": str(device),
        "method": method,
    }
    if method == "decomposition":
        sub = dec["subsystem"]
        attrs.update({"grid_state_names": list(sub.state_names), "pair_system": sub.describe(),
                      "pairs": [list(p) for p in dec["pairs"]], "combine": dec["combine"]})
        if cfg.store == "box":
            axes, values = gt.crop_to_box(sub, axes, values)
    elif cfg.store == "box":
        axes, values = gt.crop_to_box(system, axes, values)
    return write_groundtruth(out, axes, times, values, attrs)


# ---- training stages ----------------------------------------------------------------------------
def partial_path(out: str | Path) -> Path:
    """The resumable checkpoint beside a training stage's output."""
    return Path(str(out) + ".partial")


def metrics_path(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.stem + ".metrics.jsonl")


def _seed_for(seed: int, *keys: int) -> int:
    state = np.random.SeedSequence([int(seed), *map(int, keys)]).generate_state(2, dtype=np.uint32)
    return int(state[0]) << 31 | int(state[1]) >> 1


def _generator(device: torch.device, seed: int) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(seed)
    return g


def _restore(ck: dict, model, opt, sched, gen) -> None:
    model.load_state_dict(ck["model"])
    if opt is not None and ck.get("optimizer") is not None:
        opt.load_state_dict(ck["optimizer"])
    if sched is not None and ck.get("scheduler") is not None:
        sched.load_state_dict(ck["scheduler"])
    if gen is not None:
        gen.set_state(ck["rng"])


def _state_from(ck: dict, phase: str | None = None):
    from reachcli.train import TrainState

    return TrainState(phase=phase or ck["phase"], step=int(ck["step"]), lam=float(ck["lambda"]),
                      refinements=int(ck.get("refinements", 0)), pending_refine=bool(ck.get("pending_refine")),
                      labels_path=str(ck.get("labels_path", "")), history=list(ck.get("history", [])),
                      seconds=float(ck.get("seconds", 0.0)), parents=list(ck.get("parents", [])))


def _check_ckpt_system(path, ck: dict, system: System) -> None:
    check_system(path, {"system_name": ck.get("system_name"), "state_names": ck.get("state_names"),
                        "horizon": ck.get("horizon")}, system)


def _check_ckpt_model(path, ck: dict, model_cfg) -> None:
    """A stage that goes on from a checkpoint builds the config's network: refuse one the weights don't fit.

    A different omega or output scale loads without a shape error and would silently train another function.
    """
    mine = asdict(model_cfg)
    for key, theirs in (ck.get("model_config") or {}).items():
        if key in mine and mine[key] != theirs:
            raise ReachError(f"{path}: its network has model.{key} = {theirs}, the config's is {mine[key]} "
                             f"(pass --set model.{key}={theirs} to go on from it)")


def _resumable(config: Config, out: Path, phase: str) -> dict | None:
    """The partial checkpoint of an interrupted run of this stage, if there is one for this config."""
    from reachcli.train import load_checkpoint

    partial = partial_path(out)
    if not partial.exists():
        return None
    ck = load_checkpoint(partial)
    same = (ck.get("training_digest") == config.training_digest() if "training_digest" in ck
            else ck.get("config_digest") == config.digest())
    if ck.get("phase") != phase or not same:
        raise ReachError(f"{partial}: an interrupted {ck.get('phase')} run with another config; "
                         "delete it to start over")
    return ck


def _finish(partial: Path, out: Path) -> Path:
    partial.replace(out)
    return out


def refine_labels(config: Config, system: System, vf, t_switch: float, index: int, out: str | Path,
                  parents: list) -> Path:
    """Refinement (spec 2): MPC labels over [t_switch - H_R, T] guided by a learned V, bootstrapped."""
    big_t = float(system.horizon)
    horizon = min((big_t - t_switch) + config.curriculum.refine_every, big_t)
    device = resolve_device(config.device)
    seed = _seed_for(config.seed, 1000 + index)
    res = mpc.generate(system, config.mpc, seed, device, value_fn=vf, t_switch=t_switch, horizon=horizon)
    t, x, v = bootstrap_labels(system, res["traj_x"], res["traj_t0"], config.mpc.dt,
                               config.bootstrap.keep_initial, config.bootstrap.box_margin)
    attrs = {**provenance(config, "refine", parents), **system_attrs(system), "dt": config.mpc.dt,
             "mpc": config.to_dict()["mpc"], "num_states": int(len(res["t"])), "refinement": int(index),
             "t_switch": float(t_switch), "mpc_horizon": float(horizon), "seconds": float(res["seconds"]),
             "shard": ""}
    return write_labels(out, LabelSet(t=t, x=x, v=v, attrs=attrs))


def near_boundary_states(system: System, vf, n: int, t: float, band: float, g: torch.Generator, device,
                         chunk: int = 20_000, max_draws: int = 2_000_000) -> torch.Tensor:
    """``n`` uniform states with |V(t, x)| < band (rejection sampling): the finetune's labels where the
    verified level is decided."""
    found, have, drawn = [], 0, 0
    while have < n:
        if drawn >= max_draws:
            raise ReachError(f"config key 'finetune.boundary_band' ({band:g}): only {have} of {drawn} uniform "
                             f"states have |V| below it, {n} wanted; widen the band")
        x = system.sample_states(chunk, g, device=device)
        with torch.no_grad():
            v = vf.value(torch.full((chunk,), t, dtype=x.dtype, device=device), x)
        found.append(x[v.abs() < band])
        have += len(found[-1])
        drawn += chunk
    return torch.cat(found)[:n]


def policy_labels(config: Config, system: System, vf, index: int, out: str | Path, parents: list) -> Path:
    """Finetune labels (spec 4): costs of rolling out the learned safe policy, bootstrapped and thinned."""
    fc = config.finetune
    device = resolve_device(config.device)
    big_t = float(system.horizon)
    full = int(round(big_t / fc.dt))
    k_max = int(math.floor((1.0 + config.train.time_margin) * big_t / fc.dt + 1e-6))
    nb = int(math.ceil(fc.num_states / fc.batch_size))
    seed = _seed_for(config.seed, 2000 + index)
    ts, xs, vs = [], [], []
    start = time.perf_counter()
    for b in range(nb):
        g = mpc.batch_generator(seed, b, device)
        size = min(fc.batch_size, fc.num_states - b * fc.batch_size)
        x0 = system.sample_states(size, g, device=device)
        k = full if b <= int(math.ceil(nb / 2)) else int(torch.randint(1, k_max + 1, (1,), generator=g, device=device))
        steps = torch.full((size,), k, dtype=torch.long, device=device)
        t0 = big_t - steps.to(x0.dtype) * fc.dt
        n_edge = int(round(size * fc.boundary_fraction)) if k == full else 0  # t0 = 0, where verify looks
        if n_edge:
            x0[:n_edge] = near_boundary_states(system, vf, n_edge, 0.0, fc.boundary_band, g, device)
        zeros = torch.zeros(size, k, system.control_dim, device=device)
        traj_x, _ = mpc.rollout_trajectory(system, x0, zeros, steps, fc.dt, vf.safe_control, t0,
                                           torch.zeros_like(steps), config.mpc.integrator)
        t, x, v = bootstrap_labels(system, traj_x.cpu().numpy(), t0.cpu().numpy(), fc.dt,
                                   config.bootstrap.keep_initial, config.bootstrap.box_margin)
        keep = np.abs(t) < fc.dt / 2
        keep |= torch.rand(len(t), generator=g, device=device).cpu().numpy() < fc.keep_fraction
        ts.append(t[keep])
        xs.append(x[keep])
        vs.append(v[keep])
    attrs = {**provenance(config, "policy-labels", parents), **system_attrs(system), "dt": fc.dt,
             "num_states": fc.num_states, "relabel": int(index), "seconds": time.perf_counter() - start, "shard": ""}
    labels = LabelSet(t=np.concatenate(ts), x=np.concatenate(xs), v=np.concatenate(vs), attrs=attrs)
    return write_labels(out, labels)


def failure_pool(config: Config, system: System, vf, labels_path: str | Path, previous: str | Path | None,
                 out: str | Path) -> Path:
    """The previous pool plus the false positives of ``labels_path`` under ``vf`` (labels unsafe where the
    network says safe): the rare failures that a uniform draw of the labels would rarely show the finetune."""
    from reachcli.losses import false_positives

    new = read_labels(labels_path, system)
    v = vf.value(torch.as_tensor(new.t), torch.as_tensor(new.x))
    keep = false_positives(system, v, torch.as_tensor(new.v, device=v.device)).cpu().numpy()
    t, x, val = new.t[keep], new.x[keep], new.v[keep]
    parents = [str(labels_path)]
    if previous is not None:
        old = read_labels(previous, system)
        t, x, val = np.concatenate([old.t, t]), np.concatenate([old.x, x]), np.concatenate([old.v, val])
        parents.append(str(previous))
    attrs = {**provenance(config, "failure-pool", parents), **system_attrs(system),
             "found": int(keep.sum()), "relabel": int(new.attrs.get("relabel", 0)), "shard": ""}
    return write_labels(out, LabelSet(t=t, x=x, v=val, attrs=attrs))


def _labels(path, system, device):
    from reachcli.train import Labels

    return Labels(read_labels(path, system), device)


def pretrain(config: Config, inp: str | Path, out: str | Path) -> Path:
    """Alg. 2 lines 1-4: supervised fit of V_theta to a label set; resumes an interrupted run."""
    from reachcli import train

    system, device, out = build_system(config), resolve_device(config.device), Path(out)
    labels = _labels(inp, system, device)
    torch.manual_seed(config.seed)
    model = train.build_model(system, config.model, device)
    opt = train.make_optimizer(model, config.train.lr)
    gen = _generator(device, _seed_for(config.seed, 1))
    state = train.TrainState(phase="pretrain", labels_path=str(inp), parents=[str(inp)])
    ck = _resumable(config, out, "pretrain")
    if ck is not None:
        _restore(ck, model, opt, None, gen)
        state = _state_from(ck)
    log = train.MetricsLog(metrics_path(out), "pretrain", state.step)
    train.run_phase(config, system, model, opt, None, state, gen, labels, config.pretrain.steps,
                    partial_path(out), log)
    return _finish(partial_path(out), out)


def curriculum(config: Config, inp: str | Path | None, init: str | Path | None, out: str | Path,
               from_time: float | None = None, to_time: float | None = None) -> Path:
    """Alg. 2 lines 5-16, or one segment of it (``from_time`` > ``to_time``), refining labels in process.

    A segment that ends where a refinement is due leaves it to a ``refine`` job: the next segment
    takes that job's labels as ``inp``.
    """
    from reachcli import train
    from reachcli.valuefn import NetworkValueFunction

    system, device, out = build_system(config), resolve_device(config.device), Path(out)
    big_t = float(system.horizon)
    cc = config.curriculum
    torch.manual_seed(config.seed)
    model = train.build_model(system, config.model, device)
    opt = train.make_optimizer(model, config.train.lr)
    gen = _generator(device, _seed_for(config.seed, 1))
    state = train.TrainState(phase="curriculum", lam=cc.lambda_init)
    ck = _resumable(config, out, "curriculum")
    if ck is not None:
        _restore(ck, model, opt, None, gen)
        state = _state_from(ck)
    elif init is not None:
        ick = train.load_checkpoint(init)
        _check_ckpt_system(init, ick, system)
        _check_ckpt_model(init, ick, config.model)
        _restore(ick, model, opt, None, gen)
        if ick["phase"] == "curriculum":
            state = _state_from(ick)
            if state.step >= cc.steps:
                raise ReachError(f"{init}: its curriculum is already complete (step {state.step} of {cc.steps})")
        elif ick["phase"] == "pretrain":
            state.seconds = 0.0
            state.history = [*ick.get("history", []), ["pretrain", int(ick["step"])]]
            state.labels_path = str(ick.get("labels_path", ""))
        else:
            raise ReachError(f"{init}: a {ick['phase']} checkpoint cannot start a curriculum")
        for g in opt.param_groups:
            g["lr"] = config.train.lr
    if from_time is not None:
        now = train.window_start(config, "curriculum", state.step, big_t)
        if abs(now - from_time) > big_t / cc.steps + 1e-9:
            raise ReachError(f"--from-time {from_time}: the checkpoint's window starts at t = {now:.4f}")
    if state.pending_refine and inp is None:
        raise ReachError(f"{init}: a refinement is due here; give its labels with --input (reach refine)")
    if ck is None:
        state.parents = [str(p) for p in (init, inp) if p is not None]
    if inp is not None:
        state.labels_path = str(inp)
        state.pending_refine = False
    if not state.labels_path and cc.use_data:
        raise ReachError("curriculum: give a label set with --input")
    labels = _labels(state.labels_path, system, device) if cc.use_data else None
    end = cc.steps if to_time is None or to_time <= 0 else train.step_below(config, to_time, big_t)
    if end <= state.step:
        raise ReachError(f"--to-time {to_time}: the window is already there (step {state.step})")

    def refine_hook(t_now: float, st: train.TrainState):
        st.refinements += 1
        path = out.with_name(f"{out.stem}.refine-{st.refinements}.h5")
        refine_labels(config, system, NetworkValueFunction(model), t_now, st.refinements, path,
                      [str(partial_path(out))])
        st.labels_path = str(path)
        return _labels(path, system, device)

    log = train.MetricsLog(metrics_path(out), "curriculum", state.step)
    train.run_phase(config, system, model, opt, None, state, gen, labels, end, partial_path(out), log,
                    refine_hook=refine_hook)
    return _finish(partial_path(out), out)


def refine(config: Config, init: str | Path, out: str | Path, time_: float | None = None) -> Path:
    """Standalone refinement: a checkpoint and a window start -> new labels (what curriculum does in process)."""
    from reachcli import train
    from reachcli.valuefn import load_value_function

    system = build_system(config)
    ck = train.load_checkpoint(init)
    _check_ckpt_system(init, ck, system)
    big_t = float(system.horizon)
    t_now = time_ if time_ is not None else train.window_start(config, ck["phase"], int(ck["step"]), big_t)
    index = int(ck.get("refinements", 0)) if ck.get("pending_refine") else int(ck.get("refinements", 0)) + 1
    vf = load_value_function(init, device=resolve_device(config.device))
    return refine_labels(config, system, vf, t_now, index, out, [str(init)])


def finetune(config: Config, init: str | Path, out: str | Path) -> Path:
    """Alg. 2 lines 17-18: PDE + lambda x FP-weighted data loss at t = 0, on learned-policy labels."""
    from reachcli import train
    from reachcli.valuefn import NetworkValueFunction

    system, device, out = build_system(config), resolve_device(config.device), Path(out)
    fc = config.finetune
    if not 0.0 <= fc.boundary_fraction <= 1.0:
        raise ReachError(f"config key 'finetune.boundary_fraction' must be in [0, 1], got {fc.boundary_fraction}")
    if not fc.boundary_band > 0.0:
        raise ReachError(f"config key 'finetune.boundary_band' must be > 0, got {fc.boundary_band}")
    if fc.relabel_every < 1:
        raise ReachError(f"config key 'finetune.relabel_every' must be >= 1, got {fc.relabel_every}")
    if not 0.0 <= fc.failure_fraction < 1.0:
        raise ReachError(f"config key 'finetune.failure_fraction' must be in [0, 1), got {fc.failure_fraction}")
    if fc.pde_points < 0:
        raise ReachError(f"config key 'finetune.pde_points' must be >= 0 (0: train.pde_points), got {fc.pde_points}")
    ick = train.load_checkpoint(init)
    _check_ckpt_system(init, ick, system)
    _check_ckpt_model(init, ick, config.model)
    model = train.build_model(system, config.model, device)
    opt = train.make_optimizer(model, fc.lr)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, fc.lr_decay)
    gen = _generator(device, _seed_for(config.seed, 1))
    ck = _resumable(config, out, "finetune")
    if ck is not None:
        _restore(ck, model, opt, sched, gen)
        state = _state_from(ck)
    else:
        _restore(ick, model, opt, None, gen)
        for g in opt.param_groups:
            g["lr"] = fc.lr
            g["initial_lr"] = fc.lr
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, fc.lr_decay)
        state = train.TrainState(phase="finetune", lam=float(ick["lambda"]), parents=[str(init)],
                                 history=[*ick.get("history", []), [ick["phase"], int(ick["step"])]])

    def relabel(st: train.TrainState):
        index = st.step // fc.relabel_every
        path = out.with_name(f"{out.stem}.labels-{index}.h5")
        if not path.exists():
            policy_labels(config, system, NetworkValueFunction(model), index, path, [str(init)])
        st.labels_path = str(path)
        labels = _labels(path, system, device)
        if fc.failure_fraction <= 0.0:
            return labels
        pool = out.with_name(f"{out.stem}.failures-{index}.h5")
        if not pool.exists():  # the network now is the one that drew these labels (also on a resume)
            previous = out.with_name(f"{out.stem}.failures-{index - 1}.h5") if index else None
            failure_pool(config, system, NetworkValueFunction(model), path, previous, pool)
        return train.MixedLabels(labels, _labels(pool, system, device), fc.failure_fraction)

    labels = relabel(state)
    log = train.MetricsLog(metrics_path(out), "finetune", state.step)
    train.run_phase(config, system, model, opt, sched, state, gen, labels, fc.steps, partial_path(out), log,
                    relabel_hook=relabel)
    return _finish(partial_path(out), out)


# ---- verification ---------------------------------------------------------------------------------
def verify(config: Config, model_path: str | Path, out: str | Path, method: str | None = None,
           ground_truth_path: str | Path | None = None, log=print) -> dict:
    """delta, verified safe set and recovered volume of a learned V (and metrics against a ground truth)."""
    import json

    from reachcli import verify as ver
    from reachcli.artifacts import atomic_path
    from reachcli.valuefn import load_value_function

    system, device = build_system(config), resolve_device(config.device)
    vc = config.verify
    method = method or vc.method
    if method not in ("scenario", "conformal"):
        raise ReachError(f"--method {method!r}: expected scenario or conformal")
    if not (0 < vc.epsilon < 1 and 0 < vc.beta < 1):
        raise ReachError("config keys 'verify.epsilon' and 'verify.beta' must be in (0, 1)")
    vf = load_value_function(model_path, device=device)
    if getattr(vf, "system", None) is not None and vf.system.name != system.name:
        raise ReachError(f"{model_path}: a value function of {vf.system.name!r}, not {system.name!r}")
    truth = load_value_function(ground_truth_path) if ground_truth_path is not None else None
    if truth is not None and truth.system.name != system.name:
        raise ReachError(f"{ground_truth_path}: a ground truth of {truth.system.name!r}, not {system.name!r}")
    g = _generator(device, _seed_for(config.seed, 3000))
    start = time.perf_counter()
    res = (ver.scenario if method == "scenario" else ver.conformal)(system, vf, vc, g, device, log)
    delta = res["delta"]
    vols = ver.volumes(system, vf, delta, vc.volume_samples, g, device)
    report = {
        "delta": delta if math.isfinite(delta) else None,
        "learned_volume": vols["learned_volume"],
        "recovered_volume": vols["recovered_volume"],
        "epsilon": vc.epsilon,
        "beta": vc.beta,
        "method": method,
        **{k: v for k, v in res.items() if k != "delta"},
        "volume_samples": vols["volume_samples"],
        "dt": vc.dt,
        "seed": config.seed,
        "model": str(model_path),
        "system": system.name,
        "mode": system.mode,
        "config_digest": config.digest(),
        **runtime(),
        "seconds": time.perf_counter() - start,
    }
    slices = {}
    for name, fixed in vc.slices.items():
        x = ver.slice_states(system, system.sample_states(vc.volume_samples, g, device=device, verify=True), fixed)
        v = vf.value(torch.zeros(x.shape[0], device=device), x)
        slices[name] = {"fixed": fixed, "learned_volume": float(ver.in_set(system, v, 0.0).float().mean()),
                        "recovered_volume": float(ver.in_set(system, v, delta).float().mean())
                        if math.isfinite(delta) else 0.0}
    if truth is not None:
        report["ground_truth"] = {"file": str(ground_truth_path),
                                  **ver.compare(system, vf, truth, delta, vc.volume_samples, g, device)}
        for name, fixed in vc.slices.items():
            slices[name]["ground_truth"] = ver.compare(system, vf, truth, delta, vc.volume_samples, g, device, fixed)
    report["slices"] = slices
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(report, indent=2, default=float))
    return report
