"""Hardware abstraction: the arm and wrench-sensor interfaces (:mod:`hw.interfaces`) and the
real drivers, found by name through :mod:`align_ctrl.registry` (entry points in
``pyproject.toml``): ATI Net F/T over UDP RDT (:mod:`hw.netft_udp`) and over CAN
(:mod:`hw.netft_can`), sharing the wire protocol (:mod:`hw.netft_protocol`) with the emulators
of :mod:`sim`, and the Kinova Gen3 over the Kortex API (:mod:`hw.kortex`). Tested against those
emulators and a fake ``kortex_api``, not yet on real devices; ``align_ctrl`` never imports it.
"""
