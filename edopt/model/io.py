"""The model's I/O in one import: TOML problem files (:mod:`edopt.model.read`,
:mod:`edopt.model.write`) and the JSON output of results, used by every later stage.

JSON: :func:`to_jsonable` turns numpy scalars and arrays into JSON-safe objects (NaN ->
null, ±inf -> "inf"/"-inf") and :func:`dumps` writes the text.  Nothing is ever written
except through :func:`write_atomic` (temporary name, then rename).
"""
from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from .read import load_problem, parse_problem
from .write import problem_to_toml, write_atomic, write_problem

__all__ = ["load_problem", "parse_problem", "write_problem", "problem_to_toml", "write_atomic",
           "to_jsonable", "dumps"]


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays (recursively) into JSON-safe Python objects."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def dumps(obj: Any, **kw) -> str:
    """JSON text of ``obj`` (numpy-aware, NaN -> null, ±inf -> "inf"/"-inf")."""
    return json.dumps(to_jsonable(obj), **kw)
