"""Tools around the services: ``demo``, ``soak``, ``hosts``, ``replay``, ``report`` and the offline commands
(``reproduce``, ``sysid``, ``synth``, ``bench``)."""
