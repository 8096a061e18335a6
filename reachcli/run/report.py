"""Text for a researcher: the table of a verify report, and a case folder's summary (time per stage,
volumes, delta, the conformal curve's eps, MSE and FP rate)."""

from __future__ import annotations

from pathlib import Path

from reachcli.errors import ReachError
from reachcli.method.certificate import certificate
from reachcli.run.artifacts import read_attrs, read_json
from reachcli.run.graph import STAGES, output


def _set_text(r: dict) -> str:
    kind = r.get("verified_set")
    cert = certificate(r)
    if cert.kind == "failed":
        stopped = f"; the rounds stopped at delta = {r['delta']:.5f}" if r.get("delta") is not None else ""
        return f"not verified: {cert.reason}{stopped}"
    if kind == "whole_box":
        return "the whole box (no rollout failed)"
    if kind == "empty":
        return "empty (no level meets eps)"
    return f"V {'>' if r.get('mode', 'avoid') == 'avoid' else '<'} delta = {r['delta']:.5f}"


def curve_at(r: dict, eps: float) -> dict | None:
    """The largest set of the report's conformal curve whose eps meets ``eps``."""
    for c in r.get("curve") or []:
        if c["epsilon"] <= eps and c["in_set"] > 0:
            return c
    return None


def verify_line(r: dict) -> str:
    """The verify command's last line: the set, and its recovered volume only where it is verified."""
    cert = certificate(r)
    return f"verified set: {cert.text()}" + (f", recovered volume {100 * r['recovered_volume']:.2f}%"
                                             if cert.kind != "failed" else "")


def format_report(r: dict) -> str:
    """The printed table of a verify.json."""
    good = r.get("good_set", "safe")
    failed = certificate(r).kind == "failed"

    def pct(value: float, digits: int = 2) -> str:
        return "- (not verified)" if failed else f"{100 * value:.{digits}f}%"

    rows = [("method", r["method"]), ("epsilon / beta", f"{r['epsilon']:g} / {r['beta']:g}"),
            ("verified set", _set_text(r)), ("guarantee holds", r.get("guarantee_holds")),
            *([("rounds converged", "no: the last round still had violations; delta moved to their worst, "
                                    "which only the re-check tested")]
              if r.get("converged") is False and r.get("verified_set") != "empty" else []),
            ("learned volume", f"{100 * r['learned_volume']:.2f}%"),
            ("recovered volume", pct(r["recovered_volume"]))]
    for rd in r.get("rounds", []):
        where = "whole box" if rd["delta"] is None else f"delta {rd['delta']:.4g}"
        if rd["violations"] is None:
            rows.append((f"round {rd['round']}", f"{where}: too few states in {rd['drawn']:,} draws: empty"))
        else:
            rows.append((f"round {rd['round']}",
                         f"{where}: {rd['violations']} violations / {rd['samples']:,} rollouts"))
    rc = r.get("recheck")
    if rc and rc.get("violations") is not None:
        rows.append(("re-check", f"{rc['violations']} violations / {rc['samples']:,} fresh rollouts: "
                                 f"eps <= {rc['epsilon_bound']:.2e} at confidence 1 - beta"))
    best = curve_at(r, r["epsilon"])
    if r.get("curve"):
        if best is None:
            txt = f"no set of the curve reaches eps {r['epsilon']:g}"
        else:
            where = "the whole box" if best["delta"] is None else f"delta {best['delta']:.4g}"
            txt = f"eps {best['epsilon']:.2e} at {where}: {100 * best['volume']:.2f}% of the box"
        rows.append(("conformal curve", f"{txt} ({r.get('curve_source', '')})"))
    gt = r.get("ground_truth")
    if gt:
        rows += [("MSE vs truth", f"{gt['mse']:.4f}"), (f"true {good} volume", f"{100 * gt['true_volume']:.2f}%"),
                 (f"recovered of true {good}", pct(gt["recovered_of_true"])),
                 ("FP rate", pct(gt["fp_rate"], 3) + ("" if failed else " of the verified set")),
                 ("FN rate", pct(gt["fn_rate"]) + ("" if failed else f" of the truly {good} states"))]
    for name, sl in r.get("slices", {}).items():
        txt = f"recovered {pct(sl['recovered_volume'])}, learned {100 * sl['learned_volume']:.2f}%"
        if "ground_truth" in sl:
            g = sl["ground_truth"]
            txt += f", true {100 * g['true_volume']:.2f}%, MSE {g['mse']:.4f}, FP {pct(g['fp_rate'], 3)}"
        rows.append((f"slice {name}", txt))
    rows.append(("time", f"{r['seconds']:.1f} s"))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)


def stage_times(folder: str | Path) -> list[tuple[str, float, str]]:
    """``(stage, seconds, detail)`` of each stage output present in a case folder, in pipeline order."""
    from reachcli.run.checkpoint import load_checkpoint

    folder = Path(folder)
    rows = []
    for st in STAGES:
        path = folder / st.output
        if st.name in ("plot", "refine") or not path.exists():
            continue
        if path.suffix == ".h5":
            a = read_attrs(path)
            sec = float(a.get("seconds") or (a.get("solver") or {}).get("seconds") or 0.0)
            extra = f"{a['num_labels']:,} labels" if "num_labels" in a else \
                f"grid {'x'.join(map(str, a['solver']['grid_shape']))}" + \
                (f" per pair, {len(a['pairs'])} pairs" if a.get("method") == "decomposition" else "")
        elif path.suffix == ".pt":
            ck = load_checkpoint(path)
            sec = float(ck.get("seconds", 0.0))
            extra = f"{ck['step']:,} steps, lambda {ck['lambda']:.3g}"
        elif st.name == "filter":
            r = read_json(path)
            sec = float(r.get("seconds", 0.0))
            extra = f"{len(r.get('filters', {}))} filters x {r.get('episodes')} episodes of {r.get('horizon_s')} s"
        else:
            r = read_json(path)
            sec = float(r.get("seconds", 0.0))
            extra = f"{r.get('method')}, verified set: {certificate(r).text()}"
        rows.append((st.name, sec, extra))
    return rows


def summary(folder: str | Path) -> str:
    """The table a pipeline ends with: time and a detail per stage, then the verify report's table."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ReachError(f"{folder}: no such folder")
    rows = stage_times(folder)
    total = sum(sec for _, sec, _ in rows)
    lines = [f"{'stage':<14} {'seconds':>9}  detail"]
    lines += [f"{what:<14} {sec:>9.1f}  {extra}" for what, sec, extra in rows]
    lines.append(f"{'total':<14} {total:>9.1f}  ({total / 60:.1f} min)")
    vj = folder / output("verify")
    if vj.exists():
        from reachcli.run.stages.evaluate import read_report

        lines += ["", format_report(read_report(vj))]
    fj = folder / output("filter")
    if fj.exists():
        lines += ["", format_filter(read_json(fj))]
    return "\n".join(lines)


def format_filter(report: dict) -> str:
    """The printed table of a filter report: one row per filter."""
    rows = [("filter", "collisions", "mean distance", "interventions", "latency median / p99",
             "certified: collisions within T / episode, eps")]
    for name, f in report["filters"].items():
        lat = (f"{f['latency_ms_median']:.2f} / {f['latency_ms_p99']:.2f} ms"
               if f.get("latency_ms_median") is not None else "-")
        c = f.get("certified")
        cert = (f"{c['violations']['T']} / {c['violations']['episode']} of {c['samples']:,}, eps "
                f"{c['epsilon_T']:.3g} / {c['epsilon_episode']:.3g}" if c else "-")
        rows.append((name, f"{f['collisions']} / {f['episodes']} ({100 * f['collision_rate']:.0f}%)",
                     f"{f['mean_distance_m']:.1f} m", f"{100 * f['intervention_rate']:.1f}%", lat, cert))
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  " + "  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows)


def _mdate(path: Path) -> str:
    """A file's modification date (for reports written before they recorded their own)."""
    import datetime as dt

    return dt.datetime.fromtimestamp(path.stat().st_mtime, dt.timezone.utc).date().isoformat()


def results(root: str | Path = "artifacts", profile: str | None = None) -> str:
    """Every case's pipeline run under ``root`` (``<case>/<profile>[-seed<N>]/verify.json``) as one markdown table:
    verified set, recovered volume, the conformal curve's set at the report's eps, MSE, the pipeline's time, and
    the date, commit and threads of its verify report. A failed guarantee shows no recovered volume."""
    import re

    from reachcli.run.stages.evaluate import read_report

    root = Path(root)
    found = []
    for path in sorted(root.glob("*/*/verify.json")):
        m = re.fullmatch(r"(.+?)(?:-seed(\d+))?", path.parent.name)
        if profile is None or m.group(1) == profile:
            found.append((path, m.group(1), m.group(2)))
    if not found:
        where = f"{root}/*/{profile or '*'}[-seed<N>]/verify.json"
        raise ReachError(f"{where}: no verify report yet (run a case's pipeline first: make <case>)")
    head = ["case", "profile", "seed", "verified set", "recovered volume", "conformal set at eps", "MSE",
            "pipeline time", "date", "commit", "threads"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for path, prof, _ in found:
        r = read_report(path)
        cert = certificate(r)
        gt = r.get("ground_truth") or {}
        if cert.kind == "failed":
            rec = "- (not verified)"
        else:
            rec = f"{100 * r['recovered_volume']:.2f}%"
            if gt.get("recovered_of_true") is not None:
                rec += f" ({100 * gt['recovered_of_true']:.2f}% of the true set)"
        best = curve_at(r, r["epsilon"])
        conf = "-" if best is None else (f"{100 * best['volume']:.2f}% (eps {best['epsilon']:.1e})")
        secs = sum(sec for _, sec, _ in stage_times(path.parent))
        mse = "-" if gt.get("mse") is None else f"{gt['mse']:.4f}"
        date = (r.get("created") or "")[:10] or f"{_mdate(path)} (file)"
        cells = [path.parent.parent.name, prof, str(r.get("seed", "")), cert.text(), rec, conf, mse,
                 f"{secs / 60:.1f} min", date, r.get("commit") or "-", str(r.get("torch_threads", "-"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def info(file: Path) -> str:
    """``reach info``: an artifact's attributes and datasets (a checkpoint's phase and step, a report's table)."""
    import json

    from reachcli.run.artifacts import describe_file

    file = Path(file)
    if file.suffix == ".json":
        from reachcli.run.stages.evaluate import read_report

        r = read_report(file)
        return f"{file}  (verify report of {r.get('system')}, {r.get('model')})\n" + format_report(r)
    if file.suffix == ".pt" or file.name.endswith(".partial"):
        from reachcli.run.checkpoint import load_checkpoint

        ck = load_checkpoint(file)
        lines = [f"{file}  (checkpoint, {file.stat().st_size / 1e6:.2f} MB)"]
        for k in ("phase", "step", "lambda", "refinements", "pending_refine", "labels_path", "history", "parents",
                  "seconds", "system", "system_name", "state_names", "horizon", "mode", "seed", "config_digest",
                  "stage_digest", "model_config", "torch_version", "torch_threads"):
            lines.append(f"  {k:<22} {ck.get(k)}")
        lines.append(f"  {'parameters':<22} {sum(v.numel() for v in ck['model'].values()):,}")
        lines.append(f"  {'config':<22} {json.dumps(ck['config'], sort_keys=True)[:400]}")
        return "\n".join(lines)
    attrs, rows = describe_file(file)
    lines = [f"{file}  ({attrs.get('kind', '?')}, {file.stat().st_size / 1e6:.2f} MB)"]
    for k in sorted(attrs):
        v = attrs[k]
        if k == "config":
            v = json.dumps(v, sort_keys=True)
            v = v if len(v) < 200 else v[:197] + "..."
        lines.append(f"  {k:<22} {v}")
    lines += [f"  [{name}] {list(shape)} {dtype} {nbytes / 1e6:.2f} MB" for name, shape, dtype, nbytes in rows]
    return "\n".join(lines)
