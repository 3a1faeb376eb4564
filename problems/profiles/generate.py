"""Write edopt day problems from SimBench's 15-minute profiles (run from anywhere).

    pip install -e '.[data]' && python problems/profiles/generate.py

Only this script imports ``simbench`` (the ``data`` extra, pinned); edopt itself loads the
TOML files it writes.  SimBench rather than demandlib: it ships measured-shape PV and wind
profiles as well as the BDEW standard load profiles (demandlib has the loads only), all at
15 minutes over one year, inside the package (no download).

The rules below are edopt's choices (the paper has no day of data):

- **the day**: DAY (a Tuesday near midsummer, so PV and wind both move), 96 intervals of
  15 min, horizon 86 400 s; interval k is [900 k, 900 (k + 1)) s and an event at 900 k
  (k = 1..95) puts its loads (and, at a tier change, its prices) in force.
- **loads**: each subgrid follows one SimBench aggregate load profile (``*_pload``
  columns of ``LoadProfile.csv``, the list LOAD_PROFILES, cycled over the subgrids); every
  bus load of the subgrid is LOAD_LEVEL times its base load (the source file's ``load``)
  times the profile divided by the profile's mean over the day, so the day's mean is
  LOAD_LEVEL times the base file's load.  LOAD_LEVEL = 1.25, not 1: with the paper's loads
  as daily means the night valley makes UG3's target Wᵀ P_M* negative (the subgrids
  weighted on the dear UG3 export), and the Lemma has no R for a non-positive target.
- **renewables as negative load** (not must-take units: edopt's model has no unit with a
  fixed output, and a negative load is what the subgrid's meters see): each subgrid
  carries one SimBench RES profile (``RESProfile.csv``, values per unit of installed
  power), PV on the odd subgrids and wind on the even ones (1-based), installed power
  RES_SHARE of the subgrid's mean load, subtracted from the bus with the largest base load.
- **time-of-use tariff**: the UG prices are the base file's prices times a tier's
  per-UG multipliers (TARIFF), a tier per hour of the day (TIERS): off-peak 00-07 and
  22-24 h, mid 07-17 and 20-22 h, peak 17-20 h.  The multipliers differ between UGs, so
  a tier change moves the MC targets Wρ in direction, not only in scale (weights designed
  for one tier do not reach the next one's targets).  On the paper's prices
  [0.1, 0.4, 0.8] $/kWh the tiers are [0.1, 0.3, 0.5], [0.1, 0.4, 0.8] and [0.2, 0.6, 1.0].
- loads are rounded to 1 W (3 decimals in kW); event weights ``redesign`` (the day study
  ``edopt day`` replaces the rule per run).

Files: ``paper-day.toml`` (problems/paper/case1.toml's DGs, W and graphs) and
``synth100-day.toml`` (edopt.model.synth.random_problem(100, seed=SEED) for the
structure).  The script raises unless every subgrid imports and every UG target Wᵀ P_M*
is positive in every interval (the Lemma needs a positive Perron vector for R).
"""
from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
DAY = "21.06.2016"
STEP = 900.0  # [s]
INTERVALS = 96
#: SimBench's aggregate grid-level load profiles (a subgrid serves many customers; the
#: single-customer BDEW columns H0-*, G*-* swing up to 5x their mean within the day)
LOAD_PROFILES = ("lv_rural1", "mv_comm", "lv_semiurb5", "mv_urban", "lv_rural2", "mv_semiurb",
                 "lv_urban6", "mv_rural")
LOAD_LEVEL = 1.25
PV_PROFILES = tuple(f"PV{k}" for k in range(1, 9))
WIND_PROFILES = tuple(f"WP{k}" for k in range(1, 13))
RES_SHARE = 0.3
TARIFF = {"off-peak": (1.0, 0.75, 0.625), "mid": (1.0, 1.0, 1.0), "peak": (2.0, 1.5, 1.25)}
TIERS = ["off-peak"] * 7 + ["mid"] * 10 + ["peak"] * 3 + ["mid"] * 2 + ["off-peak"] * 2
SEED = 27


def read_profiles(columns, kind: str) -> dict[str, np.ndarray]:
    """The DAY's 96 values of each named SimBench profile (``kind``: ``Load`` or ``RES``)."""
    import pandas as pd
    sb = importlib.import_module("simbench")
    path = (Path(sb.__file__).parent / "networks" / "1-complete_data-mixed-all-0-sw"
            / f"{kind}Profile.csv")
    want = {c + "_pload" if kind == "Load" else c: c for c in columns}
    day, month, year = (int(v) for v in DAY.split("."))
    # the row of DAY 00:00: 96 a day from 1 January, less the rows a clock change dropped
    # (found in a window around the estimate, so the 50 MB file is not parsed whole)
    est = int((np.datetime64(f"{year}-{month:02d}-{day:02d}") - np.datetime64(f"{year}-01-01")).astype(int)) * 96
    lo = max(est - 96, 0)
    win = pd.read_csv(path, sep=";", usecols=["time"], skiprows=range(1, lo + 1), nrows=192)["time"]
    start = lo + int(np.flatnonzero(win.str.startswith(DAY + " 00:00"))[0])
    df = pd.read_csv(path, sep=";", usecols=["time", *want], skiprows=range(1, start + 1),
                     nrows=INTERVALS)
    if not (df["time"].iloc[0].startswith(DAY + " 00:00") and df["time"].iloc[-1].startswith(DAY + " 23:45")):
        raise RuntimeError(f"{path}: the day {DAY} is not 96 rows of 15 min")
    return {short: df[col].to_numpy(float) for col, short in want.items()}


def day_loads(p, loads, res) -> np.ndarray:
    """(96, n) bus loads [kW] of problem ``p``: subgrid j follows LOAD_PROFILES[j % 8] and
    carries renewable res[j] (rules in the module docstring)."""
    out = np.empty((INTERVALS, p.n))
    for j in range(p.m):
        idx = np.flatnonzero(p.dg_subgrid == j)
        prof = loads[LOAD_PROFILES[j % len(LOAD_PROFILES)]]
        out[:, idx] = LOAD_LEVEL * p.load[idx][None, :] * (prof / prof.mean())[:, None]
        big = idx[np.argmax(p.load[idx])]
        out[:, big] -= RES_SHARE * LOAD_LEVEL * p.load[idx].sum() * res[j]
    return np.round(out, 3)


def day_problem(base, name: str, description: str, loads, res):
    """``base`` over the DAY: its loads and prices as events every 15 minutes."""
    from edopt.model.problem import Event

    L = day_loads(base, loads, res)
    tier_prices = {t: np.round(base.prices * np.array(f), 6) for t, f in TARIFF.items()}
    prices = [tier_prices[TIERS[int(k * STEP // 3600)]] for k in range(INTERVALS)]
    events = [Event(time=k * STEP, loads=L[k],
                    prices=None if np.array_equal(prices[k], prices[k - 1]) else prices[k],
                    weights="redesign") for k in range(1, INTERVALS)]
    p = dataclasses.replace(base, name=name, description=description, load=L[0],
                            prices=prices[0], horizon=INTERVALS * STEP, events=tuple(events),
                            initial=None)
    for seg in p.segments:  # the Lemma needs every UG target positive
        tgt = p.ug_target(seg.t_start)
        if not np.all(tgt > 0):
            raise RuntimeError(f"{name}: UG target {tgt} not positive in interval {seg.index}")
    return p


HEADER = """# {title}
# Generated by problems/profiles/generate.py from SimBench 1.6.3's profiles of {day}
# (LoadProfile.csv, RESProfile.csv of 1-complete_data-mixed-all-0-sw); rules in that
# script's docstring: subgrid loads follow SimBench aggregate load profiles (daily mean
# 1.25 x the base file's loads), PV/wind as negative load ({share:g} of the subgrid's base
# load installed), UG prices by a time-of-use tariff (off-peak/mid/peak multipliers per UG).
# {structure}
# 96 intervals of 15 min (events every 900 s); run with `edopt day FILE`.

"""


def main():
    import sys
    sys.path.insert(0, str(ROOT))
    from edopt.model.read import load_problem
    from edopt.model.synth import random_problem
    from edopt.model.write import problem_to_toml

    loads = read_profiles(LOAD_PROFILES, "Load")
    res = read_profiles(PV_PROFILES + WIND_PROFILES, "RES")
    paper = load_problem(ROOT / "problems" / "paper" / "case1.toml")
    synth = random_problem(100, seed=SEED, horizon=INTERVALS * STEP)
    for fname, base, title, structure in (
            ("paper-day.toml", paper, "The paper's 8-subgrid system over one day",
             "Structure: problems/paper/case1.toml (DGs, W, graphs, K1, K2, base prices)."),
            ("synth100-day.toml", synth, "A 100-subgrid system over one day",
             f"Structure: edopt.model.synth.random_problem(100, seed={SEED}) (400 DGs, 3 UGs).")):
        rs = [res[(PV_PROFILES if j % 2 == 0 else WIND_PROFILES)[(j // 2) % (8 if j % 2 == 0 else 12)]]
              for j in range(base.m)]
        p = day_problem(base, fname.removesuffix(".toml"), title, loads, rs)
        text = HEADER.format(title=title, day=DAY, share=RES_SHARE, structure=structure)
        (HERE / fname).write_text(text + problem_to_toml(p))
        print("wrote", HERE / fname)


if __name__ == "__main__":
    main()
