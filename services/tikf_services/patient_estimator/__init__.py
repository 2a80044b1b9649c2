"""patient-estimator: the delay-aware filter run in real time (:mod:`.core` without Zenoh, :mod:`.service`)."""

from tikf_services.patient_estimator.core import EstimatorConfig, EstimatorCore, Lane, LocalService  # noqa: F401
from tikf_services.patient_estimator.service import main, run  # noqa: F401
