"""The communication study of issue 13: stability map (h × d), MC error under loss, and
the link-failure table (weights ``fixed``, ``renormalize``, ``local``, ``redesign``).

``edopt margins FILE --report DIR`` writes ``communication.md``, ``stability_map.png`` and
``loss.png`` into DIR.  :func:`comm_study` computes every number (margins, spectral
radii, sampled runs, verification); :func:`edopt.report.comm.render_comm_report` only
renders them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import numpy as np

from ..errors import OptionError
from ..verify.margins import margins, stability_map
from ..pipeline import verify_plan

__all__ = ["CommStudy", "comm_study", "link_study", "failing_link", "write_comm_report",
           "LINK_RULES"]

#: Steps [s] and delays [steps] of the stability map; loss probabilities of the loss study.
MAP_STEPS = np.round(np.linspace(0.02, 0.6, 30), 4)
MAP_DELAYS = np.arange(0, 13)
LOSSES = (0.0, 0.1, 0.3, 0.5)
LOSS_SAMPLE, LOSS_DELAY, LOSS_SEED = 0.1, 2, 0
#: The estimator's loss rules the study runs (edopt.run.sampled): each loss p > 0 under each.
LOSS_RULES = ("none", "running-sum")
#: The weight rules compared after a link failure (problems/README.md, "Link events").
LINK_RULES = ("fixed", "renormalize", "local", "redesign")


@dataclass(frozen=True, eq=False)
class CommStudy:
    """Every number of the communication report (:func:`comm_study`), rendered by
    :func:`edopt.report.comm.render_comm_report`."""

    problem_name: str
    segment: int
    steps: np.ndarray
    delays: np.ndarray
    rho: np.ndarray  # (len(steps), len(delays)) spectral radius, marginal modes excluded
    max_step: float
    positive_step: float
    margin_by_step: list  # delay_margin_steps per step (inf, int, -1, None)
    continuous_delay_margin: float
    loss_runs: list = field(default_factory=list)  # dicts per loss probability
    link: tuple | None = None  # (receiver, sender, time [s]) of the link-failure study
    link_runs: list = field(default_factory=list)  # dicts per weight rule
    loss_sample: float = LOSS_SAMPLE  # the loss runs' step h [s], delay d [steps] and seed
    loss_delay: int = LOSS_DELAY
    loss_seed: int = LOSS_SEED


def comm_study(problem, plan, *, segment: int = 0, steps=MAP_STEPS, delays=MAP_DELAYS,
               losses=LOSSES, links: bool = True) -> CommStudy:
    """Every number of the report (a plan with ground truth is needed for the loss runs).

    With ``links`` the link-failure table is computed too (:func:`link_study` of
    :func:`failing_link` at horizon/3, each rule of :data:`LINK_RULES`)."""
    sp_ = plan.segments[segment]
    rho = stability_map(problem, sp_, steps, delays)
    m0 = margins(problem, plan).segments[segment]
    by_step = [margins(problem, plan, sample=float(h)).segments[segment].delay_margin_steps
               for h in steps]
    runs = []
    for p_loss, rule in ((p_, r_) for r_ in LOSS_RULES for p_ in losses
                         if r_ == "none" or p_ > 0):
        extra = {} if rule == "none" else {"loss_compensation": rule}
        ver = verify_plan(plan, model="sampled", options={
            "sample": LOSS_SAMPLE, "delay": LOSS_DELAY, "loss": p_loss, "seed": LOSS_SEED,
            **extra})
        tr = ver.trajectory
        cols = tr.segment_of_column() == segment
        g = sp_.optimum.gamma[problem.dg_subgrid]
        err = np.max(np.abs(tr.lam[:, cols] - g[:, None]), axis=0)
        s = ver.segments[segment]
        runs.append({"loss": p_loss, "rule": rule, "time": tr.time[cols], "mc_error": err,
                     **{c: s.check(c).value for c in ("VF01", "VF03", "VF04", "VF06", "VF11")},
                     "passed": s.passed})
    link, link_runs = None, []
    if links:
        pair = failing_link(problem)
        if pair is not None:
            t_fail = float(problem.horizon) / 3
            link_runs = link_study(problem, pair, time=t_fail)
            link = (problem.subgrid_names[pair[0]], problem.subgrid_names[pair[1]], t_fail)
    return CommStudy(problem.name, segment, np.asarray(steps), np.asarray(delays), rho,
                     m0.max_step, m0.positive_step, by_step, m0.continuous_delay_margin, runs,
                     link, link_runs, LOSS_SAMPLE, LOSS_DELAY, LOSS_SEED)


def failing_link(problem) -> tuple[int, int] | None:
    """The first edge of 𝒜 (``flexible_edges`` order) whose receiver keeps another in-edge
    when it fails, as (receiver, sender) indices; None when every receiver has one in-edge.

    On the paper's Case 1 this is SG2 <- SG1 (SG2 also hears SG4), the link of
    problems/links/.
    """
    deg = np.bincount(problem.flex_edges[:, 0], minlength=problem.m)
    for r, s in problem.flex_edges:
        if deg[r] >= 2:
            return int(r), int(s)
    return None


def link_study(problem, link: tuple[int, int], *, time: float, rules=LINK_RULES) -> list[dict]:
    """The link ``link`` = (receiver, sender) of 𝒜 fails at ``time`` [s]; for each weight
    rule, the plan, the continuous run and its verification.

    Returns one dict per rule: ``rule``, the steady errors at the end of the horizon of the
    segment after the failure (``mc_error`` = VF01 [$/kWh], ``ug_error`` = VF06 [kW]),
    ``residual`` (VF09, eq. (sle)), ``passed`` (that segment) and the plan's ``decision``
    and ``warnings`` for Ω.  A rule the plan cannot apply (``redesign`` on a graph that
    is no longer strongly connected) gives ``error`` and no numbers.
    """
    import dataclasses

    from ..errors import DesignError
    from ..model.problem import Event, Problem
    from ..pipeline import verify_problem

    if any(abs(ev.time - time) < 1e-9 for ev in problem.events):
        raise OptionError(f"link study: an event of the problem is already at t = {time:g} s")
    out = []
    for rule in rules:
        ev = Event(float(time), weights=rule, link_down=(("flexible", int(link[0]),
                                                           int(link[1])),))
        kw = {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem)}
        kw["events"] = tuple(sorted(problem.events + (ev,), key=lambda e: e.time))
        k = [e.time for e in kw["events"]].index(ev.time) + 1  # the segment after it
        p = Problem(**kw)
        try:
            ver = verify_problem(p)
        except DesignError as e:
            out.append({"rule": rule, "error": str(e)})
            continue
        pl, s = ver.plan, ver.segments[k]
        dec = [d for d in pl.segments[k].decisions if d.graph == "omega"]
        out.append({"rule": rule, "mc_error": s.check("VF01").value,
                    "ug_error": s.check("VF06").value, "residual": s.check("VF09").value,
                    "passed": s.passed, "decision": dec[0].reason if dec else "",
                    "warnings": list(pl.segments[k].warnings)})
    return out


def write_comm_report(problem, plan, out) -> None:
    """:func:`comm_study` then :func:`edopt.report.comm.render_comm_report`."""
    from ..report.comm import render_comm_report

    render_comm_report(comm_study(problem, plan), out)
