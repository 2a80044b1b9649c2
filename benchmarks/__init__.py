"""The benchmarks of a source checkout: ``suite`` (``tikf bench``), ``oracles`` (the filterpy reference filters),
``loader`` (the JIGSAWS loader's speed) and the pipeline scripts ``live``, ``khz``, ``sessions``, ``micro``."""
