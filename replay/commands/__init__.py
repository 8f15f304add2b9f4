"""One module per ``virdo-est`` sub-command; each exposes a click command or group named ``command``."""
