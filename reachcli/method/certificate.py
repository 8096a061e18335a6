"""What a verify report certifies: its set only where its guarantee holds.

A scenario run whose rounds did not converge, or whose re-check failed, still reports the level it stopped
at (``verified_set: level`` with a delta, useful for a diagnosis); it certifies nothing. Every consumer of a
delta (tables, summaries, filters, plots, exports) reads the report through :func:`certificate`, so that a
failed guarantee reads as "not verified" everywhere, with the reason instead of a recovered volume.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Certificate:
    """``kind``: level | whole_box | empty | failed; ``delta`` only for a verified level; ``reason`` unless verified."""

    kind: str
    delta: float | None = None
    reason: str | None = None

    @property
    def verified(self) -> bool:
        """A set that holds its guarantee (a level or the whole box)."""
        return self.kind in ("level", "whole_box")

    def text(self) -> str:
        """One phrase for tables: the level, the whole box, or why there is no verified set."""
        if self.kind == "level":
            return f"delta {self.delta:.4g}"
        if self.kind == "whole_box":
            return "the whole box"
        return f"not verified: {self.reason}"


def failure_reason(report: dict) -> str | None:
    """Why a report's guarantee does not hold (None where it does)."""
    kind = report.get("verified_set")
    if kind == "empty":
        return "no level meets eps (the verified set is empty)"
    holds = report.get("guarantee_holds")
    if holds is True:
        return None
    if holds is None:
        return "the report does not say whether its guarantee holds"
    rc = report.get("recheck") or {}
    eps = report.get("epsilon")
    if rc.get("violations") is not None and rc.get("epsilon_bound") is not None and eps is not None \
            and rc["epsilon_bound"] > eps:
        return (f"the re-check found {rc['violations']} violations among {rc['samples']:,} fresh rollouts "
                f"(eps <= {rc['epsilon_bound']:.2e} > {eps:g})")
    if rc and rc.get("violations") is None:
        return "the re-check found too few states in the set to test it"
    if report.get("converged") is False:
        last = (report.get("rounds") or [{}])[-1]
        return (f"the scenario rounds did not converge (round {last.get('round')} still had "
                f"{last.get('violations')} violations)")
    return "the guarantee does not hold"


def certificate(report: dict) -> Certificate:
    """The verified set of a verify report (a dict read from ``verify.json``), or why there is none."""
    reason = failure_reason(report)
    kind = report.get("verified_set")
    if reason is not None:
        return Certificate("empty" if kind == "empty" else "failed", None, reason)
    if kind == "level":
        return Certificate("level", float(report["delta"]))
    return Certificate(kind)


def table_fields(report: dict) -> dict:
    """What a table row (compare, ablation) reads of a verify report: the set, its recovered volumes and FP rate
    where it is verified, and ``not_verified`` (the reason) where its guarantee failed."""
    cert = certificate(report)
    failed = cert.kind == "failed"  # no recovered volume (an empty set's is 0: it certifies that none is verified)
    truth = report.get("ground_truth") or {}
    first = next(iter((report.get("slices") or {}).values()), None) or {}

    def held(section: dict, key: str) -> float | None:
        return None if failed else section.get(key)

    return {"verified_set": cert.kind, "delta": cert.delta, "not_verified": cert.reason if failed else None,
            "recovered_volume": held(report, "recovered_volume"),
            "recovered_of_true": held(truth, "recovered_of_true"), "fp_rate": held(truth, "fp_rate"),
            "slice_recovered": held(first, "recovered_volume"),
            "commit": report.get("commit"), "created": report.get("created")}
