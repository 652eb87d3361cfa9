"""Hardware abstraction: the DBC protocol, pure codecs and the python-can bus adapter."""
