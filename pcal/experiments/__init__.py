"""Experiments: the paper's tables on your data, resumable, with a report.

An :class:`Experiment` is cells (:class:`Cell`: setting x strategy x budget x recipe
variant) x seeds on one task's converted source and target; each run follows the official
recipe (:mod:`~pcal.experiments.recipes`, shipped with pcal) with the experiment's
:class:`ExperimentConfig` over it. :func:`run_experiment` trains what is not done yet (a
killed run resumes), each finished run a :class:`RunResult` file, and :func:`write_report`
makes the report::

    from pathlib import Path
    from pcal.experiments import Experiment, parse_cells, run_experiment, write_report

    exp = Experiment("syn2kitti", target=Path("kitti_u"), source=Path("syn_u"),
                     out=Path("exp"), cells=tuple(parse_cells("al-vcd,asfda-vcd")),
                     seeds=(0, 1, 2))
    write_report(exp.out, "syn2kitti", run_experiment(exp))
"""

from pcal.experiments.cells import BUDGET, Cell, parse_cells
from pcal.experiments.experiment import Experiment, ExperimentConfig, Run
from pcal.experiments.report import write_report
from pcal.experiments.results import RunResult
from pcal.experiments.runner import OutOfTimeError, pending, run_experiment

__all__ = ["BUDGET", "Cell", "Experiment", "ExperimentConfig", "OutOfTimeError", "Run",
           "RunResult", "parse_cells", "pending", "run_experiment", "write_report"]
