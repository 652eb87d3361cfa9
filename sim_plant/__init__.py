"""Nonlinear balancing-car physics, sensor models and emulated CAN nodes."""
from base.numba_cache import use_writable_cache as _use_writable_cache

_use_writable_cache(__path__[0])   # before any module here imports numba (cache=True)
