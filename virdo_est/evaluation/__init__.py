"""Evaluation of a trained model on a dataset, one module per part: ``config``, ``inputs``, ``table``,
``deflection``, ``results``, ``interpolation``, ``figures``. :mod:`virdo_est.evaluate` holds their public
names in one place (the overview of the metrics is there); this package imports nothing itself and no
module of it imports torch at import time."""
