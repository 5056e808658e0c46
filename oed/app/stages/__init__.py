"""Pipeline stages: files in, files out (the output contract of the spec).

One module per command: :mod:`.model`, :mod:`.fim`, :mod:`.design`, :mod:`.prelim`,
:mod:`.trials`, :mod:`.table`, :mod:`.fit`, :mod:`.sequential`, :mod:`.next` and
:mod:`.population`; :mod:`.common` holds what they share.  Each stage is a plain
function over a study (or model) file that computes everything first -- through the
library (:mod:`oed.studies` for the comparisons, :mod:`oed.report` for figures and
text) -- and only then writes its files (each atomically), so a failed stage never
leaves a half-written result.  The command line (:mod:`oed.app.cli`) is built in one
place over these functions, re-exported here.
"""
from __future__ import annotations

from oed.app.stages.common import (DESIGN_FILES, FIT_FILES, MAX_DESIGN_N, PRELIM_FILES,
                                   ROBOT_FILES, TABLE_FILES, TRIALS_FILES, design_files,
                                   design_theta, read_estimates_csv, read_trials_csv,
                                   results_dir, trial_columns, trials_frame)
from oed.app.stages.design import run_design
from oed.app.stages.fim import fim_report
from oed.app.stages.fit import run_fit
from oed.app.stages.model import model_report
from oed.app.stages.next import NEXT_FILES, run_next
from oed.app.stages.population import POPULATION_FILES, run_population_stage
from oed.app.stages.prelim import run_prelim
from oed.app.stages.sequential import (MONTE_CARLO_FILES, SEQUENTIAL_FILES,
                                       run_sequential_stage)
from oed.app.stages.table import run_table
from oed.app.stages.trials import run_trials_stage

__all__ = ["results_dir", "design_theta", "model_report", "fim_report", "run_design",
           "run_prelim", "run_trials_stage", "run_table", "run_fit", "run_sequential_stage",
           "run_next", "run_population_stage", "read_trials_csv", "trial_columns",
           "trials_frame", "read_estimates_csv", "design_files", "MAX_DESIGN_N",
           "DESIGN_FILES", "PRELIM_FILES", "ROBOT_FILES", "TRIALS_FILES", "TABLE_FILES",
           "FIT_FILES", "SEQUENTIAL_FILES", "MONTE_CARLO_FILES", "NEXT_FILES",
           "POPULATION_FILES"]
