"""Hardware abstraction: the arm and wrench-sensor interfaces (:mod:`hw.interfaces`) and the
real drivers, found by name through :mod:`align_ctrl.registry`: ATI Net F/T over UDP and CAN
(wire protocol shared with :mod:`sim`'s emulators) and the Kinova Gen3 over the Kortex API.
Tested against those emulators and a fake ``kortex_api``, not yet on real devices;
``align_ctrl`` never imports it.
"""
