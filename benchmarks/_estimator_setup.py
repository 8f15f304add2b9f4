"""The model, dataset and objects that the estimator benchmarks share (imported from their own folder)."""

from __future__ import annotations

from typing import Any


def model_dataset_objects(model_arg: str, dataset_dir: str, objects: str) -> tuple[Any, Any, list[str]]:
    """``load_model`` (``"default"``: the shipped model), ``load_dataset``, and the objects asked for
    (``"all"`` or comma-separated) that both hold; SystemExit with one line when there are none."""
    from virdo_est.dataset import load_dataset
    from virdo_est.model import load_model

    model = load_model(None if model_arg == "default" else model_arg)
    ds = load_dataset(dataset_dir)
    names = [o.name for o in ds.objects] if objects == "all" else objects.split(",")
    names = [n for n in names if n in model.object_names]
    if not names:
        raise SystemExit("no object of the dataset is in the model")
    return model, ds, names
