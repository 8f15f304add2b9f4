"""Two-stage VIRDO training, one module per part: ``config``, ``data``, ``losses``, ``validation``,
``checkpoint``, ``loop``, ``results``, ``health``, ``outputs``. :mod:`virdo_est.train` holds their public
names in one place (the overview is there); this package imports nothing itself, so a part loads alone."""
