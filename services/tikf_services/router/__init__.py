"""router: the Zenoh router (see :mod:`.service`)."""

from tikf_services.router.service import RouterConfig, main, run  # noqa: F401
