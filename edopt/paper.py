"""The paper's printed weight matrices (eqs. (Wt1), (Wt2), (Wt3)), for the reports.

Keyed by the shipped paper problems' names: for each segment, the Ω the paper used (or
None where it prints none, e.g. the ``-redesign`` variants after their first event).
"""
from __future__ import annotations

import numpy as np

__all__ = ["WT1", "WT2", "WT3", "R_WT1", "printed_omega", "printed_R"]

WT1 = np.array([[0, 0, 0.4651, 0, 0, 0, 0, 0], [0.1395, 0, 0, 0.4186, 0, 0, 0, 0],
                [0, 0, 0, 0.9660, 0, 0, 0.6440, 0], [0, 0, 0, 0, 0, 0, 0, 2.0930],
                [5.5813, 0, 0, 0, 0, 0, 0, 0], [0, 0.3283, 0, 0, 1.3133, 0, 0, 0],
                [0, 0, 0, 0, 0.5581, 0, 0, 0.2791], [0, 0, 0, 0, 0, 0.6977, 0, 0]])
WT2 = np.array([[0, 0, 0.5833, 0, 0, 0, 0, 0], [0.1698, 0, 0, 0.421, 0, 0, 0, 0],
                [0, 0, 0, 0.9323, 0, 0, 0.6214, 0], [0, 0, 0, 0, 0, 0, 0, 2.0393],
                [2.5486, 0, 0, 0, 0, 0, 0, 0], [0, 0.6059, 0, 0, 1.2728, 0, 0, 0],
                [0, 0, 0, 0, 0.6778, 0, 0, 0.6294], [0, 0, 0, 0, 0, 1.158, 0, 0]])
WT3 = np.array([[0, 0, 1.3953, 0, 0, 0, 0, 0], [0.6977, 0, 0, 0.6977, 0, 0, 0, 0],
                [0, 0, 0, 0.6977, 0, 0, 0.6977, 0], [0, 0, 0, 0, 0, 0, 0, 1.3953],
                [1.3953, 0, 0, 0, 0, 0, 0, 0], [0, 0.6977, 0, 0, 0.6977, 0, 0, 0],
                [0, 0, 0, 0, 0.6977, 0, 0, 0.6977], [0, 0, 0, 0, 0, 1.3953, 0, 0]])
R_WT1 = np.array([[0, 0.6, 0], [0, 0, 2.5], [0.6667, 0, 0]])

_OMEGA = {
    "paper-case1": [WT1],
    "paper-case2": [WT1, WT1, WT1],  # "the communication weights ... are the same as in Case 1"
    "paper-case3": [WT1, WT1, WT1],  # "based on Case 1"
    "paper-case2-redesign": [WT1, None, None],
    "paper-case3-redesign": [WT1, None, None],
    "paper-case4": [WT1, WT2, WT3],
}


def printed_omega(problem_name: str, segment: int):
    """The Ω the paper prints for this case and segment, or None."""
    seq = _OMEGA.get(problem_name)
    return None if seq is None or segment >= len(seq) else seq[segment]


def printed_R(problem_name: str, segment: int):
    """The paper prints one R (eq. (Wt1)), for Case 1's data."""
    return R_WT1 if problem_name in _OMEGA and segment == 0 else None
