"""``oed design``: the optimized input of a study, written to results/STUDY/design/."""
from __future__ import annotations

import logging

from oed.app.config import ConfigError, load_study
from oed.app.export import write_robot_input
from oed.app.stages.common import (MAX_DESIGN_N, assumed_motor, design_files, design_theta,
                                   output_dir)
from oed.experiment.setup import Experiment
from oed.files.formats import write_csv, write_input_csv, write_json
from oed.files.outputs import OutputSet, study_sources
from oed.studies.design import design_study

__all__ = ["run_design"]

log = logging.getLogger(__name__)


def _check_size(study, study_path) -> None:
    """ConfigError when the study's N is beyond :data:`MAX_DESIGN_N` (dense QP data)."""
    if study.N > MAX_DESIGN_N:
        raise ConfigError(f"{study_path}: field 'experiment.N': value {study.N} is outside the "
                          f"range the design runs, [8, {MAX_DESIGN_N}]: its QP data is dense (an "
                          "N x N Toeplitz block per output limit; N = 2400 takes 87 s with the "
                          "dual backend); `oed fim`, prelim, trials and fit take N up to 20000")


def run_design(study_path, theta_spec=None, out_dir=None, solver=None, qcqp=None,
               root="results") -> dict:
    """Optimize the input of a study and write design/ (input, history, summary, figures).

    Parameters
    ----------
    study_path : path of the study YAML
    theta_spec : 'nominal', a JSON file, or None (see :func:`design_theta`)
    out_dir : output directory (default results/STUDY/design)
    solver : override of design.solver (a name of ``oed.design.qp.subproblem.QP_BACKENDS``)
    qcqp : override of design.qcqp_baseline (run the Ipopt QCQP too)

    Returns
    -------
    dict : the summary written to summary.json
    """
    study = load_study(study_path)
    _check_size(study, study_path)
    theta, source = design_theta(study, study_path, theta_spec, root)
    out = output_dir(out_dir, study_path, root, "design")
    files = design_files(study)
    outset = OutputSet(out, files, "oed design", sources=study_sources(study)).reserve()
    motor, motor_source = assumed_motor(study, study_path, root)
    exp = Experiment.from_study(study, motor=motor)
    exp.model.check_stable(theta, source, "the design (the output limits of an unstable "
                                          "model)")
    run = design_study(study, exp, theta, source, study_path, solver, qcqp)
    res, summary, name = run.result, run.summary, study.model.input_name
    summary["information_noise"] = {
        "noise": study.information_noise,
        "motor_noise": None if motor is None or study.information_noise != "total" else
        {"psd": motor.psd, "time_constant": motor.time_constant, "source": motor_source}}
    # matplotlib is imported only by the stages that draw (about a second)
    from oed.report.figures import design_jobs, draw

    with outset as s:
        write_input_csv(s.path("input.csv"), res.u, study.T, name)
        write_input_csv(s.path("baseline.csv"), run.u_prbs, study.T, name)
        for lab, u in run.lab_inputs.items():
            write_input_csv(s.path(f"{lab}.csv"), u, study.T, name)
        write_csv(s.path("history.csv"), run.history)
        draw(design_jobs(run, study, s.path))
        write_json(s.path("summary.json"), summary)
        write_robot_input(s.tmp, res.u, study, theta, source, summary)
    log.info("design: trace F ratio %.4g (vs scaled PRBS %.4g) in %d iterations, %.2f s -> %s",
             summary["ratio"], summary["ratio_vs_scaled_prbs"], res.iterations, res.seconds, out)
    return summary
