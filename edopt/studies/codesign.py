"""Weights for the network: every objective's margins and rates on a grid of steps and delays.

:func:`codesign_study` designs Ω and R by each objective of the registry (the
network-aware ones, :mod:`edopt.design.robust`, once per step h or per (h, d) they design
for) and measures, for the whole sampled loop of each design (every block of
:mod:`edopt.verify.margins`, the follower blocks inside the subgrids too): the largest
stable step, the block that sets it, the delay margin at each h, ρ of the delayed
iteration at each (h, d), and the continuous rate of Ω's block.
:func:`write_codesign_report` writes ``codesign.md`` and ``codesign.json``
(:mod:`edopt.report.codesign` renders; nothing is computed there).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from ..design.plan import plan
from ..design.robust import ROBUST_MAX
from ..design.weights import REGISTRY
from ..errors import EdoptError
from ..verify.margins import loop_blocks, loop_radius, margins

__all__ = ["CodesignRow", "CodesignStudy", "codesign_study", "write_codesign_report",
           "STEPS", "DELAYS"]

#: The default grid: sampling steps h [s] and delays d [steps].
STEPS = (0.1, 0.25, 0.4)
DELAYS = (0, 1, 3)


@dataclass(frozen=True)
class CodesignRow:
    """One design and its whole loop's numbers (module docstring).

    ``designed_for`` is "" or "h = 0.25 s" / "h = 0.25 s, d = 1"; ``delay_margin[h]`` is
    inf, a whole number of steps, −1 (unstable at d = 0) or None (unknown beyond the scan);
    ``radius[(h, d)]`` is ρ of the delayed iteration (marginal modes excluded).
    """

    objective: str
    designed_for: str
    max_step: float | None
    limiting_block: str
    rate: float | None
    delay_margin: dict = field(default_factory=dict)
    radius: dict = field(default_factory=dict)
    error: str | None = None

    def to_dict(self) -> dict:
        return {"objective": self.objective, "designed_for": self.designed_for,
                "max_step": self.max_step, "limiting_block": self.limiting_block,
                "rate": self.rate, "error": self.error,
                "delay_margin": {f"{h:g}": v for h, v in self.delay_margin.items()},
                "radius": {f"{h:g},{d}": v for (h, d), v in self.radius.items()}}


@dataclass(frozen=True)
class CodesignStudy:
    problem: str
    m: int
    steps: tuple
    delays: tuple
    rows: tuple

    def to_dict(self) -> dict:
        return {"problem": self.problem, "m": self.m, "steps": list(self.steps),
                "delays": list(self.delays), "rows": [r.to_dict() for r in self.rows]}


def _designs(problem, steps, delays):
    """(objective, designed_for, sample, delay) for every design of the study."""
    out = []
    for obj in REGISTRY:
        if obj == "lp" and problem.weights.f is None:
            continue
        if obj.startswith("robust-") or obj == "fastest-sampled":
            if problem.m > ROBUST_MAX:
                continue
        if obj == "robust-delay":
            out += [(obj, f"h = {h:g} s", h, 0) for h in steps]
        elif obj == "fastest-sampled":
            out += [(obj, f"h = {h:g} s, d = {d}", h, d) for h in steps for d in delays]
        else:
            out.append((obj, "", None, 0))
    return out


def _row(problem, obj, label, h_design, d_design, steps, delays) -> CodesignRow:
    w = problem.weights
    q = replace(problem, weights=replace(w, objective=obj, sample=h_design,
                                         delay=d_design if h_design is not None else None))
    try:
        pl = plan(q, ground_truth=False)
    except EdoptError as exc:
        return CodesignRow(obj, label, None, "", None, error=str(exc))
    mg0 = margins(q, pl, at=0.0).segments[0]
    sp_ = pl.segments[0]
    blocks = loop_blocks(q, sp_.omega, sp_.R, sp_.segment)
    dm = {h: margins(q, pl, sample=h, at=0.0).segments[0].delay_margin_steps for h in steps}
    rad = {(h, d): loop_radius(blocks, h, d) for h in steps for d in delays}
    return CodesignRow(obj, label, float(mg0.max_step), mg0.limiting_block,
                       sp_.omega.certificate.rate, dm, rad)


def codesign_study(problem, *, steps=STEPS, delays=DELAYS) -> CodesignStudy:
    """Every objective's design and its whole loop's margins on the (h, d) grid, at t = 0.

    Parameters
    ----------
    problem : Problem
    steps : iterable of float
        Sampling steps h [s].
    delays : iterable of int
        Delays d [steps].
    """
    steps = tuple(float(h) for h in steps)
    delays = tuple(int(d) for d in delays)
    rows = tuple(_row(problem, *dsg, steps, delays) for dsg in _designs(problem, steps, delays))
    return CodesignStudy(problem.name, problem.m, steps, delays, rows)


def best_margin(study: CodesignStudy) -> dict:
    """Per number, the best value over the designs and which design gives it (for the text)."""
    ok = [r for r in study.rows if r.error is None]
    out = {"max_step": max(ok, key=lambda r: r.max_step)}
    for h in study.steps:
        for d in study.delays:
            out[(h, d)] = min(ok, key=lambda r: r.radius[(h, d)])
    return out


def write_codesign_report(problems, out) -> list[CodesignStudy]:
    """:func:`codesign_study` of each problem, then :func:`edopt.report.codesign.render`."""
    from ..report.codesign import render_codesign_report

    studies = [codesign_study(p) for p in problems]
    render_codesign_report(studies, out)
    return studies

