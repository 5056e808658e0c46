"""A study made concrete: model, experiment maps and the baseline input.

``Experiment.from_study(study)`` is the one entry point from a validated
:class:`oed.app.config.StudyConfig` to everything numeric; the stages, the CLI and
Python users start here.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from oed.experiment.information import cramer_rao, criterion
from oed.experiment.maps import ExperimentMaps
from oed.experiment.predictor import NonlinearPredictor, compile_default
from oed.model.closed_loop import ClosedLoopModel, build_model
from oed.experiment.signals import prbs

__all__ = ["Experiment"]

log = logging.getLogger(__name__)


@dataclass
class Experiment:
    """The study's model and maps (built once) and its baseline PRBS."""

    study: object            # the loaded study, an oed.app.config.StudyConfig
    model: ClosedLoopModel
    maps: ExperimentMaps
    build_seconds: float = field(default=0.0)
    _predictor: object = field(default=None, repr=False)
    #: the motor noise the estimators and the design assume (an
    #: :class:`oed.experiment.noise.MotorNoise`, or None)
    motor: object = None

    @classmethod
    def from_study(cls, study, motor=None) -> "Experiment":
        """The experiment of a loaded study.

        ``motor``: the motor noise to assume (e.g. the preliminary fits' estimate);
        default the study's own (``study.motor``).  The maps whiten with it under
        ``information.noise: total``.
        """
        t0 = time.perf_counter()
        motor = study.motor if motor is None else motor
        model = build_model(study.model)
        maps = ExperimentMaps(model, study.N, study.T, sigma=study.Sigma, scaling=study.scaling,
                              motor=motor if study.information_noise == "total" else None)
        dt = time.perf_counter() - t0
        log.info("built model and maps for N = %d, T = %g s in %.2f s", study.N, study.T, dt)
        return cls(study, model, maps, dt, motor=motor)

    def predictor(self, compile: bool | None = None):
        """The study's :class:`oed.experiment.predictor.NonlinearPredictor` (built on first use, kept).

        ``compile``: generate and compile C (cached on disk); default True unless the
        environment sets ``OED_COMPILE=0``.
        """
        if self._predictor is None:
            self._predictor = NonlinearPredictor(
                self.model, self.study.N, self.study.T, sigma=self.study.Sigma,
                scaling=self.study.scaling, substeps=self.study.substeps,
                compile=compile_default() if compile is None else compile)
        return self._predictor

    def total_fim(self, theta, u) -> np.ndarray:
        """``F_tot = S^T Sigma_tot^-1 S`` (p, p) of the nonlinear closed loop's sensitivities
        at theta with the full output covariance of :attr:`motor` (linearized at theta), in
        the study's scaling."""
        from oed.experiment.noise import total_whitener
        st = self.study
        white = total_whitener(self.model, theta, st.T, st.N, st.Sigma, self.motor)
        return white.fisher(self.predictor().sensitivity(theta, u))

    @property
    def times(self) -> np.ndarray:
        """Input sample times t_k = k T, k = 0..N-1 (s)."""
        return np.arange(self.study.N) * self.study.T

    def baseline(self) -> np.ndarray:
        """The study's baseline PRBS (N,), in the model's input unit; identical on every run."""
        p = self.study.prbs
        return prbs(self.study.N, p.amplitude, p.clock_period, p.register_bits, p.seed)

    def fim_report(self, u, theta, estimator: str = "linear") -> dict:
        """F(u) at theta with the study's scaling and Sigma, its criteria and Cramer-Rao std.

        ``estimator``: 'linear' (the linearized model's F, the design's: with the motor
        noise under ``information.noise: total``), 'nonlinear' (F from the sensitivities
        of the nonlinear closed loop along its trajectory, sensor noise) or 'pem' (those
        sensitivities with the full output covariance of :attr:`motor`, ``S^T Sigma_tot^-1
        S``: the prediction-error estimator's bound).
        """
        theta = self.study.model.check_theta(theta)
        names = self.study.model.names
        if estimator not in ("linear", "nonlinear", "pem"):
            raise ValueError(f"estimator must be 'linear', 'nonlinear' or 'pem', got "
                             f"{estimator!r}")
        if estimator == "pem" and self.motor is None:
            raise ValueError("the pem estimator's information needs motor noise")
        with np.errstate(over="ignore", invalid="ignore"):
            if estimator == "linear":
                F = self.maps.at(theta).fim(u)
            elif estimator == "nonlinear":
                F = self.predictor().fim(theta, u)
            else:
                F = self.total_fim(theta, u)
        if not np.all(np.isfinite(F)):
            raise FloatingPointError("the Fisher information is not finite (an overflow)")
        w = np.linalg.eigvalsh(0.5 * (F + F.T))
        tol = max(w[-1], 0.0) * F.shape[0] * np.finfo(float).eps * 10
        rank = int(np.sum(w > tol))
        if rank < F.shape[0]:
            # not identifiable from this input: no finite log det, no Cramer-Rao bound
            log.warning("F has rank %d < %d: the input does not identify every parameter",
                        rank, F.shape[0])
            logdet, std, rel, cond = None, dict.fromkeys(names), dict.fromkeys(names), None
        else:
            logdet = float(np.linalg.slogdet(F)[1])
            crb = cramer_rao(F, theta, self.study.scaling)
            std, rel = dict(zip(names, crb.std)), dict(zip(names, crb.relative_std))
            cond = float(w[-1] / w[0])
        return {
            "parameters": self.study.model.names,
            "estimator": estimator,
            "theta": theta,
            "scaling": self.study.scaling,
            "sigma": self.study.noise,
            "information_noise": "total" if estimator == "pem" or
            (estimator == "linear" and self.maps.motor is not None) else "sensor",
            "motor_noise": None if self.motor is None else
            {"psd": self.motor.psd, "time_constant": self.motor.time_constant,
             "per_sample_std": self.motor.std(self.study.T)},
            "N": self.study.N,
            "T": self.study.T,
            "fim": F,
            "trace": float(np.trace(F)),
            "logdet": logdet,
            "rank": rank,
            "condition_number": cond,
            "criteria": {name: criterion(name).value(F) if rank == F.shape[0] or name == "T"
                         else None for name in ("T", "D", "A", "E")},
            "crb_std": std,
            "crb_relative_std": rel,
        }
