"""edopt: design and verify distributed cluster economic dispatch schemes for VPPs.

The pipeline, one stage per subpackage, each taking the previous stage's frozen result::

    load_problem(path)          Problem        edopt.model
    solve_centralized(problem)  DispatchResult edopt.optimum   (the ground truth)
    plan(problem)               Plan           edopt.design    (optimum, targets, Ω, R per segment)
    simulate(problem, plan)     Trajectory     edopt.run       (or simulate_sampled, run_agents)
    verify(plan, trajectory)    Verification   edopt.verify    (``from edopt.verify import verify``)
    write_report(ver, dir)      files          edopt.report

``edopt.pipeline`` chains them for callers that start from a problem.  Names are imported
lazily: ``import edopt`` is cheap until a name that needs cvxpy is used.
"""
from .errors import DesignError, EdoptError, OptionError, ProblemError, SimulationError, SolverError
from .util.lazy import lazy_exports

__version__ = "0.1.0"

_API = {
    "load_problem": "model.read", "parse_problem": "model.read", "write_problem": "model.write",
    "Problem": "model.problem", "Event": "model.timeline", "Segment": "model.timeline",
    "WeightSpec": "model.problem",
    "DispatchResult": "optimum.result", "solve_centralized": "optimum.solve",
    "analytic_optimum": "optimum.analytic", "build_model": "optimum.build",
    "kkt_residuals": "optimum.kkt",
    "Certificate": "design.certificate", "WeightDesign": "design.weights", "design_weights": "design.weights",
    "design_graph": "design.weights", "certify": "design.certificate", "spectral_radius": "design.spectra",
    "Plan": "design.plan", "SegmentPlan": "design.plan", "Decision": "design.events", "plan": "design.plan",
    "Trajectory": "run.trajectory", "simulate": "run.continuous", "simulate_sampled": "run.sampled",
    "run_agents": "run.agents.run",
    "Verification": "verify.verification", "margins": "verify.margins",
    "write_report": "report.verification",
}
__getattr__, __dir__ = lazy_exports(__name__, _API)

__all__ = ["__version__", "EdoptError", "ProblemError", "OptionError", "SolverError", "DesignError",
           "SimulationError", *_API]
