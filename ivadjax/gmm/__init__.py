"""The Gaussian-mixture expert (seed 002 §III-B).

EM-fitted mixtures (``fit_gmm``), their densities (``log_prob``,
``responsibilities``, ``bic``), Gaussian Mixture Regression (``condition``) and the
Mahalanobis anomaly detector built on it (``fit_gmr_detector``, ``gmr_detect``), and
that detector per skill over episodes (``fit_skill_gmr``, ``skill_gmr_detect``), and the
Mahalanobis distance of small blocks in element-wise operations (``mahalanobis_small``).
"""

from ivadjax._confidence import confidence as gmr_confidence  # eq. 5; defined in a leaf module
from ivadjax.gmm._detector import (GMRDetector, fit_gmr_detector, gmr_detect,
                                   gmr_detect_modalities, make_gmr_detector)
from ivadjax.gmm._em import fit_gmm
from ivadjax.gmm._gmr import Conditional, condition
from ivadjax.gmm._mixture import GMM, bic, log_prob, make_gmm, num_parameters, responsibilities
from ivadjax.gmm._small_linalg import mahalanobis_small
from ivadjax.gmm._skills import (SkillGMR, fit_skill_gmr, fuse_modalities, skill_gmr_detect,
                                 skill_gmr_detect_all, skill_gmr_detect_modalities)

__all__ = [
    "GMM", "fit_gmm", "make_gmm", "log_prob", "responsibilities", "bic", "num_parameters",
    "Conditional", "condition",
    "GMRDetector", "fit_gmr_detector", "make_gmr_detector", "gmr_detect",
    "gmr_detect_modalities", "gmr_confidence",
    "SkillGMR", "fit_skill_gmr", "skill_gmr_detect", "skill_gmr_detect_modalities",
    "skill_gmr_detect_all", "fuse_modalities", "mahalanobis_small",
]
