"""The bottom layer every package of dualbeacon may import, and which imports none of them.

It holds what a car, the simulator and the desktop tools all agree on: the typed error hierarchy
(:mod:`base.errors`), the configuration schema and its loader (:mod:`base.config`), the nominal car
model a controller may know (:mod:`base.car`), the communication graph (:mod:`base.topology`) and
the real-time helpers (:mod:`base.realtime`), and where numba caches the compiled kernels
(:mod:`base.numba_cache`, which only sets the environment).
"""
