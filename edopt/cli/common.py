"""The steps several commands share, each written once: the problem files a list of paths
names, the execution model the options ask for, plan → run → verify through
:mod:`edopt.pipeline`, a weight design's settling time, and the solver check made before
any work.

Commands call :func:`verification` as ``common.verification`` (looked up at call time),
so a test can put a cached run in its place.
"""
from __future__ import annotations

from ..errors import OptionError
from .options import default_solver

__all__ = ["check_solver", "execution_model", "problem_paths", "run", "settling", "verification"]


def problem_paths(paths) -> list[tuple[str, object, str | None]]:
    """``(given, path, why)`` per problem file named by ``paths``, in order: a folder gives
    every ``*.toml`` under it (sorted; sweep specs left out), ``why`` is None, ``"folder"``
    (a folder without problem files: ``path`` is the folder) or ``"missing"``."""
    from pathlib import Path

    from ..studies.sweep import is_sweep_spec

    out = []
    for s in paths:
        pth = Path(s)
        if pth.is_dir():
            found = [f for f in sorted(pth.rglob("*.toml")) if not is_sweep_spec(f)]  # not problems
            out += [(str(f), f, None) for f in found] or [(s, pth, "folder")]
        else:
            out.append((s, pth, None if pth.exists() else "missing"))
    return out


def check_solver(solver: str | None, kinds=("QP",)) -> None:
    """A named cvxpy solver must be installed and able to solve every kind (before work)."""
    from ..optimum.solvers import solver_name
    for kind in kinds:
        solver_name(solver or default_solver(), kind)


def execution_model(args, **opts) -> tuple[str, dict]:
    """The execution model and its options: continuous, or sampled when --sample is given."""
    if getattr(args, "sample", None) is None:
        if getattr(args, "delay", 0) or getattr(args, "loss", 0.0) or \
                getattr(args, "seed", None) is not None or \
                getattr(args, "loss_compensation", "none") != "none":
            raise OptionError("--delay, --loss, --seed and --loss-compensation need --sample H")
        return "continuous", opts
    if opts.pop("method", "auto") != "auto":
        raise OptionError("--method applies to the continuous loop, not to --sample")
    extra = {} if getattr(args, "loss_compensation", "none") == "none" else \
        {"loss_compensation": args.loss_compensation}
    return "sampled", {"sample": args.sample, "delay": args.delay, "loss": args.loss,
                       "seed": args.seed, **extra, **opts}


def run(p, args, *, progress=None, **opts):
    """plan (no ground truth) → the continuous run, or the sampled one when --sample is
    given (edopt.pipeline); ``progress`` hears of each stage."""
    from ..design.plan import plan
    from ..pipeline import run_plan

    model, options = execution_model(args, **opts)  # bad options fail before any work
    if progress is not None:
        progress(0, 0, "planning the weights")
    pl = plan(p, objective=getattr(args, "objective", None), ground_truth=False)
    if model == "continuous":
        options["progress"] = progress
    elif progress is not None:
        progress(0, 0, "sampled agents")
    return run_plan(p, pl, model=model, options=options)


def verification(p, args, progress=None):
    """plan → run → verify, once each (edopt.pipeline), with the command's options."""
    from ..pipeline import verify_problem
    from ..verify.checks import parse_tolerances

    tol = parse_tolerances(args.tol)
    model, options = execution_model(args)
    return verify_problem(p, objective=getattr(args, "objective", None),
                          solver=getattr(args, "solver", None), model=model, options=options,
                          tolerances=tol, ignore=args.ignore, progress=progress)


def settling(p, obj, args) -> dict:
    """The closed loop with Ω and R by ``obj`` and --lo/--hi/--sample/--delay, in the
    segment at --at: ``settling`` (VF08 [s]), ``max_step`` (the whole loop's largest stable
    step [s], edopt.verify.margins) and, with --sample h, ``delay_margin`` [steps] and
    ``radius`` (ρ of the iteration at h and --delay); each None when the design or the
    simulation fails (the table row is then a finding)."""
    from dataclasses import replace

    from ..errors import EdoptError
    from ..pipeline import verify_problem
    from ..util.console import solver_output_off
    from ..verify.margins import loop_blocks, loop_radius, margins

    w = p.weights
    h, d = getattr(args, "sample", None), getattr(args, "delay", None)
    q = replace(p, weights=replace(w, lo=w.lo if args.lo is None else args.lo,
                                   hi=w.hi if args.hi is None else args.hi,
                                   sample=w.sample if h is None else h,
                                   delay=w.delay if d is None else d))
    out = {"settling": None, "max_step": None, "delay_margin": None, "radius": None}
    try:
        with solver_output_off():
            ver = verify_problem(q, objective=obj)
    except EdoptError:
        return out
    seg = next((s for s in reversed(ver.segments) if s.t_start <= args.at), ver.segments[0])
    out["settling"] = float(seg.check("VF08").value)
    h = q.weights.sample
    q = ver.plan.problem  # the problem the plan was made for (the objective in force)
    mg = margins(q, ver.plan, sample=h, at=args.at).segments[0]
    out["max_step"] = float(mg.max_step)
    if h is not None:
        out["delay_margin"] = mg.delay_margin_steps
        sp_ = ver.plan.segments[seg.index]
        d = getattr(args, "delay", None)
        d = int((q.weights.delay if d is None else d) or 0)
        out["radius"] = loop_radius(loop_blocks(q, sp_.omega, sp_.R, sp_.segment), h, d)
    return out
