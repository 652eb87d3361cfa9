"""Control core (pure, in ``firmware_py.core`` and friends) and the firmware process (the shell)."""
from base.numba_cache import use_writable_cache as _use_writable_cache

_use_writable_cache(__path__[0])   # before any module here imports numba (cache=True)
