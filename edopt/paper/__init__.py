"""What the paper prints and claims, as data (:mod:`.cases`: its matrices, its claim per
case, what edopt ran), and its errata with their evidence (:mod:`.errata`).  A base
module: any stage may import it; it imports no stage.
"""
from .cases import (PAPER_FIGURE_PANELS, PRINTED_DECIMALS, R_WT1, WT1, WT2, WT3, ClaimPart,
                    PaperCase, paper_case, perron_ratio, printed_omega, printed_R)
from .errata import (BENCHMARKS, H_VARIANTS, READINGS, benchmark_row, complexity_numbers, errata,
                     readings)

__all__ = ["WT1", "WT2", "WT3", "R_WT1", "PaperCase", "ClaimPart", "paper_case", "printed_omega",
           "printed_R", "perron_ratio", "errata", "PRINTED_DECIMALS", "PAPER_FIGURE_PANELS",
           "BENCHMARKS", "benchmark_row", "complexity_numbers", "READINGS", "H_VARIANTS",
           "readings"]
