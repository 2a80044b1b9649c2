"""network-shaper: the network model applied to each packet in real time (see :mod:`.service`)."""

from tikf_services.network_shaper.service import ShaperConfig, main, run  # noqa: F401
