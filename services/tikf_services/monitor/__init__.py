"""monitor: live accuracy and the per-trial report — :mod:`.core` (scoring, no Zenoh), :mod:`.report` (files),
:mod:`.service` (the wiring), :mod:`.dashboard` (web page, /metrics), :mod:`.recorder` (MCAP record, replay,
report from a recording)."""

from tikf_services.monitor.core import MonitorCore  # noqa: F401
from tikf_services.monitor.report import write_report  # noqa: F401
from tikf_services.monitor.service import MonitorConfig, main, run  # noqa: F401
