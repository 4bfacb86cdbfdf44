"""Hardware abstraction: arm and wrench-sensor interfaces and the real drivers.

Planned (issue 6): an arm interface and a wrench-sensor interface split into ``read()`` /
``write()``, drivers chosen by name (``netft-udp``, ``netft-can``, ``kortex``), and the device
emulators that test them byte for byte. Nothing in here is implemented yet; ``align_ctrl``
never imports this package.
"""
