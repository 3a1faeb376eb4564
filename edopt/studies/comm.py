"""The communication report of issue 13: stability map (h × d), MC error under loss, and
the link-failure table (weights ``fixed``, ``renormalize``, ``local``, ``redesign``).

``edopt margins FILE --report DIR`` writes ``communication.md``, ``stability_map.png`` and
``loss.png`` into DIR.  :func:`comm_study` computes every number (margins, spectral
radii, sampled runs, verification); :func:`render_comm_report` only renders them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import OptionError
from ..verify.margins import margins, stability_map
from ..run.sampled import simulate_sampled
from ..verify.verification import verify

__all__ = ["CommStudy", "comm_study", "link_study", "failing_link", "render_comm_report",
           "write_comm_report", "LINK_RULES"]

#: Steps [s] and delays [steps] of the stability map; loss probabilities of the loss study.
MAP_STEPS = np.round(np.linspace(0.02, 0.6, 30), 4)
MAP_DELAYS = np.arange(0, 13)
LOSSES = (0.0, 0.1, 0.3, 0.5)
LOSS_SAMPLE, LOSS_DELAY, LOSS_SEED = 0.1, 2, 0
#: The weight rules compared after a link failure (problems/README.md, "Link events").
LINK_RULES = ("fixed", "renormalize", "local", "redesign")


@dataclass(frozen=True, eq=False)
class CommStudy:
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
    for p_loss in losses:
        tr = simulate_sampled(problem, plan, sample=LOSS_SAMPLE, delay=LOSS_DELAY,
                              loss=p_loss, seed=LOSS_SEED)
        ver = verify(plan, tr)
        cols = tr.segment_of_column() == segment
        g = sp_.optimum.gamma[problem.dg_subgrid]
        err = np.max(np.abs(tr.lam[:, cols] - g[:, None]), axis=0)
        s = ver.segments[segment]
        runs.append({"loss": p_loss, "time": tr.time[cols], "mc_error": err,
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
                     link, link_runs)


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


def render_comm_report(st: CommStudy, out) -> None:
    """Markdown and two PNG figures from a :class:`CommStudy` (nothing computed here)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    stable = st.rho < 1 - 1e-12
    ax.pcolormesh(st.delays, st.steps, stable.astype(float), cmap="RdYlGn", vmin=0, vmax=1,
                  shading="nearest")
    ax.axhline(st.max_step, color="k", lw=1, ls="--", label=f"max_step = {st.max_step:.4g} s")
    ax.axhline(st.positive_step, color="b", lw=1, ls=":",
               label=f"positive_step = {st.positive_step:.4g} s")
    ax.set_xlabel("delay d [steps]")
    ax.set_ylabel("sampling step h [s]")
    ax.set_title(f"{st.problem_name}: stable (green) / unstable (red)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "stability_map.png", dpi=120, metadata={"Software": None})
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for r in st.loss_runs:
        ax.semilogy(r["time"], np.maximum(r["mc_error"], 1e-16), label=f"p = {r['loss']:g}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("max |λ_i − γ_j| [$/kWh]")
    ax.set_title(f"MC error under loss (h = {LOSS_SAMPLE:g} s, d = {LOSS_DELAY})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=120, metadata={"Software": None})
    plt.close(fig)

    def fmt_margin(v):
        return "unknown (> scan)" if v is None else ("∞" if v == np.inf else
                                                    ("unstable at d = 0" if v < 0 else f"{v:g}"))
    L = [f"# Communication: sampled agents, delays, packet loss ({st.problem_name})", "",
         "Generated by `edopt margins FILE --report DIR` (edopt.commreport); definitions in "
         "`edopt.sampled` and `edopt.margins`.", "",
         "## Stability map (segment %d)" % st.segment, "",
         f"Largest stable step without delay: **{st.max_step:.6g} s**; every delay is stable "
         f"below h = {st.positive_step:.6g} s (positive system) and wherever the certificate "
         f"holds; continuous-time delay margin: **{st.continuous_delay_margin:g} s** "
         "(delay-independent: the split is a positive delay system).", "",
         "![stability map](stability_map.png)", "",
         "Each cell is ρ of the whole delayed iteration (marginal modes excluded) at that "
         "(h, d).  Stability need not be monotone in d (a delay can be stable while a shorter "
         "one is not), so the delay margin below is the largest d with *every* delay "
         "0..d stable.", "",
         "| h [s] | delay margin [steps] |", "|---:|---:|"]
    L += [f"| {h:g} | {fmt_margin(v)} |" for h, v in zip(st.steps, st.margin_by_step)]
    L += ["", f"## MC error under packet loss (h = {LOSS_SAMPLE:g} s, d = {LOSS_DELAY}, seed "
          f"{LOSS_SEED})", "", "![MC error under loss](loss.png)", "",
          "| loss p | VF01 MC [$/kWh] | VF03 P_M [kW] | VF04 balance [kW] | VF06 UG [kW] | "
          "VF11 drift [kW] | segment passes |", "|---:|---:|---:|---:|---:|---:|:---:|"]
    L += [f"| {r['loss']:g} | {r['VF01']:.3g} | {r['VF03']:.3g} | {r['VF04']:.3g} | "
          f"{r['VF06']:.3g} | {r['VF11']:.3g} | {'yes' if r['passed'] else 'no'} |"
          for r in st.loss_runs]
    L += ["", "Under loss the MCs still converge (their loop has a unique equilibrium), but a "
          "stale χ used twice moves the estimator invariant: each P_M,j settles off the deficit "
          "by exactly its invariant's final change (VF11 is the largest excursion over the "
          "segment), so subgrids do not balance (VF04).", "",
          ]
    L += _link_table(st)
    (out / "communication.md").write_text("\n".join(L))


def _link_table(st: CommStudy) -> list[str]:
    if st.link is None:
        return ["## Link failure", "", "No link of 𝒜 can fail with its receiver keeping an "
                "in-edge (every subgrid hears one other): no table.", ""]
    r, s, t = st.link
    L = [f"## Link failure: {r} stops hearing {s} at t = {t:g} s", "",
         f"The link {r} <- {s} of 𝒜 goes down (`link_down`), nothing else changes; the "
         "weights follow by each rule (problems/README.md, \"Link events\"). Errors are "
         "those of the segment after the failure, at its end (continuous loop, exact).", "",
         "| weights | MC error VF01 [$/kWh] | UG error VF06 [kW] | (sle) residual VF09 | "
         "verdict |", "|---|---:|---:|---:|:---:|"]
    for x in st.link_runs:
        if "error" in x:
            L.append(f"| `{x['rule']}` | — | — | — | cannot design: {x['error']} |")
        else:
            L.append(f"| `{x['rule']}` | {x['mc_error']:.3g} | {x['ug_error']:.3g} | "
                     f"{x['residual']:.3g} | {'pass' if x['passed'] else 'fail'} |")
    ok = [x["rule"] for x in st.link_runs if x.get("passed")]
    bad = [x["rule"] for x in st.link_runs if not x.get("passed")]
    L += ["", f"Reach the optimum: {', '.join(ok) or 'none'}; do not: {', '.join(bad) or 'none'}. "
          f"`fixed` keeps the remaining weights and `renormalize` their row sum Σω (not "
          f"Σω v = c v), so row {r} of eq. (sle) no longer holds and the MCs settle off W_jρ; "
          f"`local` re-solves that row alone with the design's constant c = ρ(𝒜) (no central "
          "redesign); `redesign` designs anew on the reduced graph, with its own ρ.", ""]
    return L


def write_comm_report(problem, plan, out) -> None:
    """:func:`comm_study` then :func:`render_comm_report`."""
    render_comm_report(comm_study(problem, plan), out)
