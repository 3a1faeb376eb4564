"""Scenarios: scenario ``i`` of a spec as a pure function of the spec and ``i`` (its grid
point, its random draws from ``SeedSequence(seed, spawn_key=(i, axis))``) and its changes
applied to the base problem, giving a new validated :class:`~edopt.model.problem.Problem`.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace

import numpy as np

from ...errors import OptionError, ProblemError
from .spec import AXES, SweepSpec

__all__ = ["Scenario", "RANDOM_INITIAL_SPREAD", "scenario_seed", "scenario", "base_problem",
           "scenario_problem", "apply_scenario"]

#: Relative spread of λ_i(0) around W_jρ for ``initial = "random"``.
RANDOM_INITIAL_SPREAD = 0.5


@dataclass(frozen=True)
class Scenario:
    """Scenario ``index``: its base problem, its axis values and its random draws.

    ``values`` maps each axis of the spec to its value (a random ``load_scale`` is a tuple,
    one factor per subgrid); ``alpha_eps``/``beta_eps`` are the per-DG relative
    perturbations ε_i (None without that axis); ``lam0`` the random initial MCs' relative
    offsets (``initial = "random"``).
    """

    index: int
    problem: int
    values: dict
    alpha_eps: np.ndarray | None = None
    beta_eps: np.ndarray | None = None
    lam0: np.ndarray | None = None


def scenario_seed(spec: SweepSpec, index: int) -> np.random.SeedSequence:
    """``SeedSequence(spec.seed).spawn(N)[index]``, without spawning the other N − 1."""
    return np.random.SeedSequence(spec.seed, spawn_key=(int(index),))


def _stream(spec: SweepSpec, index: int, axis: str) -> np.random.Generator:
    # child j of scenario i's SeedSequence = scenario_seed(i).spawn(len(AXES))[j]
    return np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(int(index),
                                                                              AXES.index(axis))))


def scenario(spec: SweepSpec, index: int, problem=None) -> Scenario:
    """The axis values and draws of scenario ``index`` (0 <= index < len(spec)).

    Order: index = ((problem · G) + grid point) · samples + sample, the grid points in
    row-major order of the grid axes (the last axis fastest).  ``problem`` (the parsed
    base problem) is needed for the per-DG and per-subgrid draws.
    """
    N = len(spec)
    if not 0 <= index < N:
        raise OptionError(f"scenario index {index} outside [0, {N})")
    k = spec.problem_index(index)
    g = index % (spec.grid_size * spec.samples) // spec.samples
    values = {}
    for a, vals in reversed(spec.grid):
        g, r = divmod(g, len(vals))
        values[a] = vals[r]
    p = problem if problem is not None else base_problem(spec, k)
    for a, dist in spec.random:
        d = dict(dist)
        rng = _stream(spec, index, a)
        if d["distribution"] == "choice":
            values[a] = d["values"][int(rng.integers(len(d["values"])))]
        else:
            size = p.m if a == "load_scale" else None  # load scale: one factor per subgrid
            if d["distribution"] == "uniform":
                x = rng.uniform(d["low"], d["high"], size)
            else:
                x = np.exp(rng.uniform(np.log(d["low"]), np.log(d["high"]), size))
            values[a] = tuple(float(v) for v in x) if size else float(x)
    values = {a: values[a] for a in AXES if a in values}
    eps = {}
    for a in ("alpha_noise", "beta_noise"):
        if a in values:  # ε_i ~ U(−a, a) per DG, its own stream (the value's draw is before)
            rng = np.random.default_rng(np.random.SeedSequence(
                spec.seed, spawn_key=(int(index), len(AXES) + AXES.index(a))))
            eps[a] = rng.uniform(-values[a], values[a], p.n)
    lam0 = None
    if values.get("initial") == "random":
        rng = np.random.default_rng(np.random.SeedSequence(
            spec.seed, spawn_key=(int(index), 2 * len(AXES))))
        lam0 = rng.uniform(-RANDOM_INITIAL_SPREAD, RANDOM_INITIAL_SPREAD, p.n)
    return Scenario(index, k, values, eps.get("alpha_noise"), eps.get("beta_noise"), lam0)


def base_problem(spec: SweepSpec, k: int):
    """The parsed base problem ``k`` of the spec (from the text the spec carries)."""
    from ...model.io import parse_problem

    label, rel, text = spec.problems[k]
    return parse_problem(tomllib.loads(text), rel)


def _file_initial_is_default(p) -> bool:
    d = p.default_initial()
    return all(np.array_equal(getattr(p.initial, f), getattr(d, f))
               for f in ("lam", "chi", "P_M", "P_UG"))


def scenario_problem(spec: SweepSpec, index: int):
    """The validated :class:`Problem` of scenario ``index`` and the plan objective.

    Applied in this order to the base problem:

    1. ``alpha_noise``/``beta_noise`` a: α_i ← α_i(1 + ε_i), β_i ← β_i(1 + ε_i),
       ε_i ~ U(−a, a) per DG;
    2. ``load_scale`` c (one number, or one per subgrid): every bus load of subgrid j, at
       t = 0 and in every event, × c_j;
    3. ``load_step`` s: each event's load change Δd = loads_new − loads_prev becomes s·Δd
       (applied in time order, on the scaled loads);
    4. ``K1``, ``K2``, ``pinned`` (B), ``ug_pinned`` (ℋ) replaced;
    5. ``weights``: every event's rule set to ``fixed`` or ``redesign`` (``file``: as given);
    6. ``initial``: ``default`` λ(0) = β (the paper's rule on the scenario's data),
       ``optimum`` λ_i(0) = W_jρ (the loop starts at rest at the t = 0 optimum, so only
       the events excite it), ``random`` λ_i(0) = W_jρ·(1 + δ_i), δ_i ~ U(−½, ½); χ, P_M
       and P_UG follow the paper's rule (χ = 0, P_M = D − ΣP(0), P_UG = WᵀP_M).  Without
       the axis, a file's explicit ``[initial]`` is kept, else the default is recomputed.

    Returns
    -------
    (Problem, Scenario, str or None)
        The problem, the scenario, and the objective for :func:`edopt.design.plan.plan` (None:
        the file's).

    Raises
    ------
    ProblemError
        When the changed data break a rule (e.g. K1 <= 0, unknown UG name in ``ug_pinned``).
    """
    base = base_problem(spec, spec.problem_index(index))
    sc = scenario(spec, index, base)
    p, obj = apply_scenario(base, sc)
    return p, sc, obj


def apply_scenario(base, sc: Scenario):
    """The scenario's changes applied to its base problem (see :func:`scenario_problem`)."""
    v = sc.values
    p = base
    changes: dict = {}
    alpha = p.alpha * (1 + sc.alpha_eps) if sc.alpha_eps is not None else p.alpha
    beta = p.beta * (1 + sc.beta_eps) if sc.beta_eps is not None else p.beta
    changes.update(alpha=alpha, beta=beta)
    c = np.ones(p.n)
    if "load_scale" in v:
        ls = v["load_scale"]
        if isinstance(ls, tuple):
            if len(ls) != p.m:
                raise ProblemError(f"axes.load_scale: {len(ls)} factors for {p.m} subgrids")
            c = np.asarray(ls)[p.dg_subgrid]
        else:
            c = np.full(p.n, ls)
    s = v.get("load_step", 1.0)
    load0 = p.load * c
    events = []
    prev_file, prev_new = p.load, load0
    for ev in p.events:
        changes_ev = {}
        if ev.loads is not None:
            new = prev_new + s * (np.asarray(ev.loads) * c - prev_file * c)
            prev_file, prev_new = np.asarray(ev.loads), new
            changes_ev["loads"] = new
        rule = v.get("weights", "file")
        if rule != "file":
            changes_ev.update(weights=rule, omega=None, R=None)
        events.append(replace(ev, **changes_ev) if changes_ev else ev)
    changes.update(load=load0, events=tuple(events))
    for a in ("K1", "K2"):
        if a in v:
            changes[a] = v[a]
    for a, names in (("pinned", p.subgrid_names), ("ug_pinned", p.ug_names)):
        if a in v:
            bad = [x for x in v[a] if x not in names]
            if bad:
                raise ProblemError(f"axes.{a}: unknown name {bad[0]!r}; the problem has "
                                   f"{', '.join(names)}")
            changes[a] = np.isin(np.array(names), v[a])
    init = v.get("initial")
    keep_file_initial = init is None and not _file_initial_is_default(base)
    changes["initial"] = base.initial if keep_file_initial else None
    q = replace(p, **changes)
    if init in ("optimum", "random"):
        gamma = q.W @ q.prices  # W_jρ at t = 0 (eq. (MCc))
        lam = gamma[q.dg_subgrid]
        if init == "random":
            lam = lam * (1 + sc.lam0)
        q = replace(q, initial=q.initial_from(lam))
    obj = v.get("objective", "file")
    return q, None if obj == "file" else obj
