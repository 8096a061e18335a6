"""A failed guarantee is not a verified set: every consumer of a verify report (the printed table, the verify
command's line, the summary, `reach results`, compare's and the ablation's rows, the plots) shows no recovered
volume for one and says why; and a table reuses a model only when it was trained with the config's values."""

import json

import pytest

from reachcli.method.certificate import certificate, table_fields
from reachcli.run import report as rep
from reachcli.run.artifacts import write_json

HELD = {"method": "scenario", "epsilon": 1e-3, "beta": 1e-16, "verified_set": "level", "delta": 0.4,
        "guarantee_holds": True, "converged": True, "learned_volume": 0.5, "recovered_volume": 0.3171,
        "seconds": 2.0, "seed": 0, "torch_threads": 2, "commit": "abc123", "created": "2026-12-19T20:00:00+00:00",
        "rounds": [{"round": 1, "delta": None, "samples": 100, "drawn": 100, "violations": 3},
                   {"round": 2, "delta": 0.4, "samples": 100, "drawn": 300, "violations": 0}],
        "recheck": {"samples": 100, "drawn": 300, "violations": 0, "epsilon_bound": 9e-4},
        "ground_truth": {"mse": 0.01, "true_volume": 0.4, "recovered_of_true": 0.7777, "fp_rate": 0.0123,
                         "fn_rate": 0.2, "learned_volume": 0.5},
        "slices": {"K=12": {"fixed": {"K": 12.0}, "recovered_volume": 0.6543, "learned_volume": 0.7}}}
# the re-check found violations: the rounds' delta stands in the report, but nothing is verified
FAILED = {**HELD, "guarantee_holds": False,
          "recheck": {"samples": 100, "drawn": 300, "violations": 4, "epsilon_bound": 8.1e-2}}
NOT_CONVERGED = {**HELD, "guarantee_holds": False, "converged": False, "recheck": None,
                 "rounds": [{"round": 1, "delta": None, "samples": 100, "drawn": 100, "violations": 3}]}
FIGURES = ("31.71", "77.77", "65.43", "1.23")  # the volumes and FP rate a failed report must not show


def test_the_certificate_reads_the_guarantee():
    assert certificate(HELD).verified and certificate(HELD).delta == 0.4
    failed = certificate(FAILED)
    assert failed.kind == "failed" and failed.delta is None and not failed.verified
    assert "re-check found 4 violations" in failed.reason
    assert "did not converge (round 1 still had 3 violations)" in certificate(NOT_CONVERGED).reason
    assert certificate({**HELD, "verified_set": "empty", "delta": None, "guarantee_holds": False}).kind == "empty"
    assert certificate({k: v for k, v in HELD.items() if k != "guarantee_holds"}).kind == "failed"
    assert certificate({**HELD, "verified_set": "whole_box", "delta": None}).verified


@pytest.mark.parametrize("bad", [FAILED, NOT_CONVERGED])
def test_the_printed_table_and_the_verify_line_show_no_recovered_volume(bad):
    text = rep.format_report(bad)
    assert "not verified" in text and not any(f in text for f in FIGURES), text
    assert certificate(bad).reason in text
    line = rep.verify_line(bad)
    assert line.startswith("verified set: not verified:") and "recovered" not in line
    assert "31.71%" in rep.format_report(HELD) and "recovered volume 31.71%" in rep.verify_line(HELD)


def _case(root, case, folder, r):
    d = root / case / folder
    d.mkdir(parents=True)
    write_json(d / "verify.json", r)
    return d


def test_the_summary_and_the_results_table_show_no_recovered_volume(tmp_path):
    d = _case(tmp_path, "drone2d", "cpu", FAILED)
    _case(tmp_path, "pubsub", "cpu-seed1", {**HELD, "seed": 1})
    text = rep.summary(d)
    assert "not verified" in text and not any(f in text for f in FIGURES), text
    table = rep.results(tmp_path, "cpu")
    rows = {ln.split(" | ")[0].strip("| "): ln for ln in table.splitlines()[2:]}
    assert set(rows) == {"drone2d", "pubsub"}
    assert "- (not verified)" in rows["drone2d"] and "31.71" not in rows["drone2d"]
    assert "31.71% (77.77% of the true set)" in rows["pubsub"]
    assert "| 1 |" in rows["pubsub"] and "abc123" in rows["pubsub"] and "2026-12-19" in rows["pubsub"]
    with pytest.raises(Exception, match="no verify report"):
        rep.results(tmp_path, "paper")


def test_compare_and_ablation_rows_show_no_recovered_volume():
    import importlib

    ablation = importlib.import_module("reachcli.run.stages.ablation")  # the package exports the stage functions
    compare = importlib.import_module("reachcli.run.stages.compare")

    fields = table_fields(FAILED)
    assert fields["recovered_volume"] is None and fields["recovered_of_true"] is None
    assert fields["slice_recovered"] is None and fields["fp_rate"] is None and fields["delta"] is None
    row = {"method": "vanilla", "learned_volume": 0.5, "mse": 0.01, "rollout_failure_rate": 0.1,
           "train_seconds": 10.0, "slice_learned": 0.7, **{k: v for k, v in fields.items() if k != "fp_rate"}}
    md = compare.format_table({"slice": "K=12", "rows": [row]})
    assert "not verified (the re-check found 4 violations" in md and not any(f in md for f in FIGURES), md
    held = compare.format_table({"slice": "K=12", "rows": [{**row, **table_fields(HELD)}]})
    assert "31.71% (77.77% of the true set)" in held and "65.43%" in held
    rows = [{"variant": "full", **ablation.variant_fields(FAILED), "seconds": 5.0}]
    text = ablation.format_table(rows, "K=12")
    assert "full: not verified: the re-check found 4 violations" in text
    assert not any(f in text for f in FIGURES), text
    assert "31.71" in ablation.format_table([{"variant": "full", **ablation.variant_fields(HELD), "seconds": 5.0}])


def test_a_plot_draws_no_verified_contour_for_a_failed_guarantee(tmp_path, monkeypatch):
    from test_safety_filter import write_exact_checkpoint

    from reachcli.config import load_config
    from reachcli.run import plots
    from reachcli.run.stages import evaluate

    ck = write_exact_checkpoint(tmp_path / "v.h5")
    cfg = load_config(None, None, [], system="test_safety_filter:WallRacer")
    seen = []
    monkeypatch.setattr(plots, "plot_slice", lambda *a, **k: seen.append(a[6]) or tmp_path / "s.png")
    monkeypatch.setattr(plots, "plot_training", lambda logs, out: out)
    for r in (FAILED, HELD):
        write_json(tmp_path / "verify.json", {**r, "system": "wall_racer"})
        evaluate.plot(cfg, ck, tmp_path / "plots", fixed={}, verify_json=tmp_path / "verify.json")
    assert seen == [None, 0.4]  # the delta handed to the slice: none where the guarantee failed


def test_a_report_records_the_commit_and_date_of_its_code():
    from reachcli.run.artifacts import code_commit, runtime

    r = runtime()
    assert r["commit"] == code_commit() and r["created"][:4] == "2026" or r["created"][:2] == "20"
    assert r["commit"] is None or len(r["commit"].split("-")[0]) >= 7
    json.dumps(r)


def test_a_file_is_made_with_the_stages_settings_when_its_stored_config_says_so(tmp_path):
    """made_with (the graph's rule for artifacts made before its stamps) compares the digest of the sections a stage
    reads, from the config stored in the artifact: an edit of a section the stage reads makes it stale, an edit
    elsewhere does not."""
    import torch
    from conftest import PIPELINE

    from reachcli.config import load_config
    from reachcli.run.checkpoint import FORMAT
    from reachcli.run.runner import made_with

    cfg = load_config(PIPELINE, "smoke")
    edited = load_config(PIPELINE, "smoke", ["curriculum.steps=41"])
    elsewhere = load_config(PIPELINE, "smoke", ["verify.epsilon=0.1"])

    def fake(path, c):
        torch.save({"kind": "checkpoint", "format": FORMAT, "config": c.to_dict(), "seconds": 1.0}, path)
        return path

    ck = fake(tmp_path / "curriculum.pt", cfg)
    assert made_with(ck, cfg, "curriculum") and made_with(ck, elsewhere, "curriculum")
    assert not made_with(ck, edited, "curriculum") and made_with(ck, edited, "pretrain")
    write_json(tmp_path / "verify.json", {"config": cfg.to_dict()})
    assert made_with(tmp_path / "verify.json", cfg, "verify") and not made_with(tmp_path / "verify.json", elsewhere,
                                                                                 "verify")
