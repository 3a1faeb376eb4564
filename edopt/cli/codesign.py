"""Command ``codesign``: every objective's margins and rates on a grid of sampling steps and
delays (edopt.studies.codesign), printed and written as a report."""
from __future__ import annotations

from ..errors import OptionError
from .options import add_common
from .output import say

__all__ = ["add_codesign", "run_codesign", "CODESIGN"]

CODESIGN = dict(help="weights designed for the network: each objective's margins on a (h, d) grid",
                description="Design Ω and R by every objective (the network-aware robust-step, "
                "robust-delay and fastest-sampled for each step h, or h and delay d, of the grid) "
                "and measure the whole sampled loop of each design: its largest stable step, the "
                "block that sets it, its delay margin at each h and ρ at each (h, d) "
                "(edopt.studies.codesign). With --out, write codesign.md and codesign.json.",
                epilog="exit status: 0 done (the numbers are findings, not failures); 2 bad "
                "input, option or output location. Errors go to stderr as one line "
                "'edopt: error: ...'.")


def _floats(text, name):
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise OptionError(f"{name}: expected comma-separated numbers, found {text!r}") from None
    return vals


def add_codesign(c) -> None:
    c.add_argument("files", nargs="+", metavar="FILE", help="problem files (TOML)")
    c.add_argument("--steps", default="0.1,0.25,0.4", metavar="H,...",
                   help="sampling steps h [s] (default: 0.1,0.25,0.4)")
    c.add_argument("--delays", default="0,1,3", metavar="D,...",
                   help="delays d [steps] (default: 0,1,3)")
    c.add_argument("--out", default=None, metavar="DIR",
                   help="write DIR/codesign.md and DIR/codesign.json (default: print only)")
    add_common(c)


def run_codesign(args) -> int:
    from ..model.io import dumps, load_problem
    from ..report.codesign import render_codesign_report
    from ..studies.codesign import codesign_study

    steps = _floats(args.steps, "--steps")
    if not all(h > 0 for h in steps):
        raise OptionError(f"--steps: every step must be > 0 [s], found {args.steps!r}")
    delays = _floats(args.delays, "--delays")
    if not all(d >= 0 and float(d).is_integer() for d in delays):
        raise OptionError(f"--delays: whole numbers of steps >= 0, found {args.delays!r}")
    problems = [load_problem(f) for f in args.files]
    studies = [codesign_study(p, steps=steps, delays=[int(d) for d in delays]) for p in problems]
    if args.out:
        render_codesign_report(studies, args.out)
    if args.json:
        print(dumps([s.to_dict() for s in studies]))
        return 0
    for st in studies:
        ok = [r for r in st.rows if r.error is None]
        best = max(ok, key=lambda r: r.max_step)
        say(args, f"{st.problem}: {len(st.rows)} designs; largest stable step {best.max_step:.4g} s "
            f"by {best.objective} {best.designed_for}".rstrip() + f" (set by {best.limiting_block})")
        for r in st.rows:
            say(args, f"  {r.objective:<16} {r.designed_for:<18} " + (
                f"max step {r.max_step:.4f} s ({r.limiting_block}), rate {r.rate:.4g} 1/s"
                if r.error is None else f"cannot design: {r.error}"))
    if args.out:
        say(args, f"wrote {args.out}/codesign.md, codesign.json")
    return 0
