"""tikf's Zenoh services and tools (package ``tikf_services``): the wire schema (:mod:`.wire`), configuration
(:mod:`.config`), the runtime every service shares (:mod:`.runtime`), process launching (:mod:`.launch`), the
one ``tikf`` command (:mod:`.cli`); one folder per service (``router``, ``surgeon_console``, ``network_shaper``,
``patient_estimator``, ``monitor``), ``security`` (certificates, ACL) and ``tools`` (demo, soak, hosts, replay,
report, the offline commands). The science is the library ``tikf``, which knows nothing of Zenoh."""
