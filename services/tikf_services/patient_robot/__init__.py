"""patient-robot: executes the commands as the forward link delivers them and reports back (see :mod:`.service`)."""

from tikf_services.patient_robot.service import RobotConfig, main, run  # noqa: F401
