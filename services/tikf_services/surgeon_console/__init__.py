"""surgeon-console: the master's samples and the trial's announcements (see :mod:`.service`)."""

from tikf_services.surgeon_console.service import ConsoleConfig, main, run  # noqa: F401
