"""Export a trained value function as a program that a controller (a ROS node) runs with torch alone.

The program is a ``torch.export`` archive (``.pt2``): ``V, dVdx = program(t, x)``, ``t [B]`` and ``x [B, n]``
float32 on the CPU, any ``B >= 1``, gives ``V [B]`` and ``dVdx [B, n]``: those of ``value_and_grads`` (the
network's written-out input gradient plus grad l by autograd through the system's ``boundary``). Its extra
file ``reach.json`` says what it holds: system and parameters, state names and box, horizon, mode, config
digest, torch version, and under ``certificate`` what verification certified (the verify report's
``verified_set``, ``delta``, ``epsilon``, ``beta``, ``guarantee_holds`` and the verification box; ``delta`` is a
number only for a verified level, null for a failed guarantee), so a deployed filter reads its level there.

Why ``torch.export`` of a ``make_fx`` graph: ``make_fx`` with symbolic shapes records the aten operations of
the forward and of the autograd backward of l, so the graph is plain tensor operations with the batch size
symbolic and the system's tensors (an SDF grid) as constants; that graph exports with a dynamic batch and
loads with ``torch.export.load``. In torch 2.13 the direct ways fail: export of a forward that calls
``torch.autograd.grad`` breaks on a backward that reuses an output (sqrt: "fake tensor in the exported
program constant's list"), and where it traces the archive does not load ("wrap_with_set_grad_enabled is
missing val"); ``torch.func.grad`` / ``vjp`` in export: "Cannot access storage of TensorWrapper"; strict
export needs ``trace_autograd_ops`` and then does not save; ``torch.jit.trace`` bakes the backward's batch
size in. TorchScript (``script`` calling ``autograd.grad`` on a traced l) works but is deprecated in 2.13.

In a control loop, with torch alone (:func:`load_program` does the same)::

    import json, torch
    torch.set_num_threads(1)
    extra = {"reach.json": ""}
    program = torch.export.load("drone2d.pt2", extra_files=extra).module()
    meta = json.loads(extra["reach.json"])  # meta["state_names"]: the order of x; meta["mode"], ["horizon"]
    cert = meta["certificate"] or {}  # None when exported without a verify report
    level = cert.get("delta") if cert.get("verified_set") == "level" else 0.0  # 0: the learned set, uncertified
    while running:
        x = torch.tensor([read_state()], dtype=torch.float32)  # [1, n]
        v, dvdx = program(torch.zeros(1), x)  # t = 0: the value over the whole horizon; [1], [1, n]
        u = nominal(x) if v.item() > level + margin else safest(x, dvdx[0])  # "avoid": V > level is safe
        send(u)
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import torch
from torch.fx.experimental.proxy_tensor import make_fx

from reachcli import __version__
from reachcli.errors import ArgumentError, ReachError
from reachcli.method.valuefn import bounded_value, network_value_and_gradient
from reachcli.run import files
from reachcli.run.checkpoint import load_checkpoint, network

FORMAT = 1
META = "reach.json"  # the metadata's name among the archive's extra files
CALL = "V, dVdx = program(t, x): t [B], x [B, n] float32 on the CPU, B >= 1; V [B], dVdx [B, n]"


def export_program(checkpoint: str | Path, out: str | Path, example_batch: int = 8,
                   verify_json: str | Path | None = None) -> Path:
    """Write the checkpoint's V and grad_x V as a torch.export program to ``out`` (atomically), checked
    against the network at B = ``example_batch`` and B = 1 before it is written. ``verify_json`` (a report of
    this checkpoint; default: ``verify.json`` beside it, where there is one) puts its certificate in the program's
    metadata (:func:`certificate_meta`)."""
    if example_batch < 2:  # a batch of 1 would be traced as a constant size
        raise ArgumentError("example_batch", f"must be >= 2, got {example_batch}")
    checkpoint = Path(checkpoint)
    if verify_json is None and (checkpoint.parent / "verify.json").exists():
        verify_json = checkpoint.parent / "verify.json"  # the pipeline's report beside its checkpoint
    if verify_json is not None and not Path(verify_json).is_file():
        raise ArgumentError("verify", f"{verify_json}: no such verify report")
    out = files.prepare(out)
    ck = load_checkpoint(checkpoint)
    model = network(ck, "cpu")
    system = model.system
    t, x = _examples(system, example_batch)

    def value_and_gradient(t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v, g = network_value_and_gradient(model, t, x)  # the program: valuefn's rule for a network
        return bounded_value(system, x, v), g  # a reach-avoid value clipped to its bounds, as verify read it

    try:  # the system's tensors (an SDF grid) are real, not fake: they become the program's constants
        graph = make_fx(value_and_gradient, tracing_mode="symbolic", _allow_non_fake_inputs=True)(t, x)
        _name_inputs(graph, ("t", "x"))
        batch = torch.export.Dim("B", min=1)
        program = torch.export.export(graph, (t, x), dynamic_shapes=({0: batch}, {0: batch}))
    except Exception as e:  # noqa: BLE001 - data-dependent Python control flow, an op export cannot trace
        raise ReachError(f"{checkpoint}: cannot export the value of system {ck['system']!r} ({_why(e)}); its "
                         "boundary must be tensor operations without Python branches on values") from None
    _check(program.module(), value_and_gradient, t, x, checkpoint)
    meta = metadata(ck, checkpoint, system)
    meta["certificate"] = certificate_meta(verify_json, checkpoint, system) if verify_json is not None else None
    buf = io.BytesIO()
    torch.export.save(program, buf, extra_files={META: json.dumps(meta)})
    return files.write_bytes(out, buf.getbuffer())


def load_program(path: str | Path) -> tuple[torch.nn.Module, dict]:
    """The program and its metadata; torch and json only, as a user's controller would load it."""
    path = Path(path)
    if not path.is_file():
        raise ReachError(f"{path}: no such program")
    extra = {META: ""}
    try:
        program = torch.export.load(str(path), extra_files=extra).module()
    except Exception as e:  # noqa: BLE001 - truncated or foreign archive
        raise ReachError(f"{path}: not a readable exported program ({_why(e)})") from None
    meta = json.loads(extra[META] or "{}")
    if meta.get("kind") != "reach-program":
        raise ReachError(f"{path}: an exported program, but not one of reach (no {META})")
    return program, meta


def metadata(ck: dict, checkpoint: str | Path, system) -> dict:
    """What a user checks before trusting a loaded program: which system, box, horizon and training."""
    return {
        "kind": "reach-program",
        "format": FORMAT,
        "call": CALL,
        "system": ck["system"],
        "system_name": ck["system_name"],
        "system_params": ck.get("system_params") or {},
        "state_names": list(ck["state_names"]),
        "state_bounds": system.state_bounds.tolist(),
        "verify_bounds": system.verify_bounds.tolist(),  # the box of interest: where a certificate holds
        "horizon": float(ck["horizon"]),
        "mode": ck["mode"],
        "config_digest": ck.get("config_digest"),
        "model_config": ck.get("model_config"),
        "phase": ck.get("phase"),
        "step": ck.get("step"),
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest(),
        "torch_version": str(torch.__version__),
        "reach_version": __version__,
    }


def certificate_meta(verify_json: str | Path, checkpoint: str | Path, system) -> dict:
    """The verify report's certificate as the program carries it (``meta["certificate"]``): ``verified_set``
    (level, whole_box, empty, or failed where the guarantee does not hold), ``delta`` (a number only for a
    verified level: a deployed filter keeps V above it), ``epsilon``, ``beta``, ``guarantee_holds``, ``reason``
    when nothing is verified, the method and the verification box (the set is certified inside it only)."""
    from reachcli.method.certificate import certificate
    from reachcli.run.artifacts import read_json

    r = read_json(verify_json)
    if not isinstance(r, dict) or "verified_set" not in r:
        raise ReachError(f"{verify_json}: not a verify report (no 'verified_set')")
    model = r.get("model")
    if model is not None and Path(model).exists() and Path(model).resolve() != Path(checkpoint).resolve():
        raise ReachError(f"{verify_json}: a verify report of {model}, not of {checkpoint}")
    if r.get("system") not in (None, system.name):
        raise ReachError(f"{verify_json}: a verify report of {r.get('system')!r}, not of {system.name!r}")
    cert = certificate(r)
    return {"verified_set": cert.kind, "delta": cert.delta, "epsilon": r.get("epsilon"), "beta": r.get("beta"),
            "guarantee_holds": bool(r.get("guarantee_holds")), "reason": cert.reason, "method": r.get("method"),
            "verify_bounds": system.verify_bounds.tolist(), "verify_json": str(verify_json),
            "verify_sha256": hashlib.sha256(Path(verify_json).read_bytes()).hexdigest()}


def _name_inputs(graph: torch.fx.GraphModule, names: tuple[str, ...]) -> None:
    """Give the traced graph the call's argument names (make_fx says ``t_1``), which shape errors quote; an
    operation's node of that name (``aten.t`` is called ``t``) is renamed first, so no variable is shadowed."""
    nodes = list(graph.graph.nodes)
    taken = {n.name for n in nodes} | set(names)
    for node in nodes:
        if node.op != "placeholder" and node.name in names:
            fresh = next(f"{node.name}_op{i}" for i in range(len(nodes) + 1) if f"{node.name}_op{i}" not in taken)
            node.name = fresh
            taken.add(fresh)
    for node, name in zip((n for n in nodes if n.op == "placeholder"), names, strict=True):
        node.name = node.target = name
    graph.recompile()


def _examples(system, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed inputs (also the export-time check's): t uniform in [0, T], states uniform in the training box."""
    g = torch.Generator().manual_seed(0)
    x = system.sample_states(batch, g, dtype=torch.float32)
    return torch.rand(batch, generator=g) * float(system.horizon), x


def _check(program, reference, t: torch.Tensor, x: torch.Tensor, checkpoint) -> None:
    """The program against the eager network at the example batch and at B = 1 (a size traced as constant)."""
    for sl in (slice(None), slice(0, 1)):
        got, want = program(t[sl], x[sl]), reference(t[sl], x[sl])
        for name, a, b in zip(("V", "dV/dx"), got, want, strict=True):
            if a.shape != b.shape or float((a - b).abs().max()) > 1e-5 * max(1.0, float(b.abs().max())):
                raise ReachError(f"{checkpoint}: the exported program's {name} differs from the network's "
                                 f"at B = {b.shape[0]}; not written")


def _why(e: Exception) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0][:160]}" if text else type(e).__name__
