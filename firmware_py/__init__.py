"""Control core (pure, in ``firmware_py.core`` and friends) and the firmware process (the shell)."""
