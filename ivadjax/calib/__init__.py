"""Calibration: conformal thresholds with a finite-sample false-alarm guarantee, and
confidence slopes fitted by maximum likelihood (jaxopt L-BFGS).

* ``conformal_threshold(normal_scores[N], a)``: the ``ceil((N + 1)(1 - a))``-th smallest.
* ``binomial_interval(k, n)``: Clopper-Pearson interval of an achieved rate;
  ``false_alarm_rate(scores, threshold)`` measures one on fresh normal data.
* ``calibrate_gmr`` / ``calibrate_gmr_thresholds``: a ``GMRDetector``'s thresholds per
  mixture component (frame level) or per episode, from normal calibration data;
  ``calibrate_skill_gmr`` the same per skill for a ``SkillGMR``.
* ``calibrate_visual_threshold``: the visual k-NN expert's threshold from the image scores
  of normal calibration episodes (per camera frame or per episode);
  ``visual_false_alarm_rate`` measures the rate it achieves.
* ``fit_confidence_slope``, ``calibrate_confidence``, ``fit_temperature``: eq. 5's slope
  (and a gate's temperature) by NLL; ``expected_calibration_error``, ``reliability_bins``.
"""

from ivadjax.calib._confidence import (calibrate_confidence, confidence_nll,
                                       expected_calibration_error, fit_confidence_slope,
                                       fit_temperature, reliability_bins)
from ivadjax.calib._conformal import (binomial_interval, conformal_rank, conformal_threshold,
                                      false_alarm_rate, min_calibration_size)
from ivadjax.calib._gmr import (DEFAULT_TABLE_RATES, ThresholdCalibration, calibrate_gmr,
                                calibrate_gmr_thresholds, gmr_calibration_scores)
from ivadjax.calib._skills import calibrate_skill_gmr
from ivadjax.calib._visual import calibrate_visual_threshold, visual_false_alarm_rate

__all__ = [
    "conformal_threshold", "conformal_rank", "min_calibration_size", "binomial_interval",
    "false_alarm_rate",
    "ThresholdCalibration", "DEFAULT_TABLE_RATES", "calibrate_gmr", "calibrate_gmr_thresholds",
    "gmr_calibration_scores", "calibrate_skill_gmr", "calibrate_visual_threshold",
    "visual_false_alarm_rate",
    "confidence_nll", "fit_confidence_slope", "calibrate_confidence", "fit_temperature",
    "reliability_bins", "expected_calibration_error",
]
