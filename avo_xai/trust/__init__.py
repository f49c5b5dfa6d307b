"""Trust checks: can a map be trusted, and does the model look at its frames at all?

Each check is one :class:`~avo_xai.trust.base.TrustCheck` subclass in its own module; importing
this package registers the built-in ones in the order of the report: coverage, input
dependence, cascading randomisation, faithfulness (deletion, insertion, ROAD, infidelity),
memory (joint and by intervention), memory by frame (the lag profile, with ``lags``) and
agreement with the interventions (each object removed alone). A user's check registers with
:func:`register_check`.
"""

from avo_xai.trust.base import (
    CheckOutput,
    TrustCheck,
    TrustContext,
    TrustSettings,
    active_checks,
    register_check,
    registered_checks,
)
from avo_xai.trust.coverage import CoverageCheck
from avo_xai.trust.input_dependence import InputDependenceCheck, probe_frames
from avo_xai.trust.sanity import SanityCheck, cascading_randomisation
from avo_xai.trust.faithfulness import FaithfulnessCheck
from avo_xai.trust.memory import MemoryCheck
from avo_xai.trust.lags import LagCheck, attribute_lags
from avo_xai.trust.agreement import AgreementCheck
from avo_xai.trust.curves import FaithfulnessCurves, faithfulness_of_frame
from avo_xai.trust.perturbation import infidelity, sensitivity
from avo_xai.trust.road import noisy_linear_imputation

__all__ = ["AgreementCheck", "CheckOutput", "CoverageCheck", "FaithfulnessCheck", "FaithfulnessCurves", "InputDependenceCheck",
           "LagCheck", "MemoryCheck", "attribute_lags", "SanityCheck", "TrustCheck", "TrustContext", "TrustSettings", "active_checks",
           "cascading_randomisation", "faithfulness_of_frame", "infidelity", "noisy_linear_imputation",
           "probe_frames", "register_check", "registered_checks", "sensitivity"]
