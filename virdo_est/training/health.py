"""Checks of a trained model against its training data: contact features that carry no contact
information (:func:`contact_feature_health`).
"""

from __future__ import annotations

import numpy as np
import torch

from virdo_est.model.virdo import VirdoModel
from virdo_est.training.data import TrainingData


def contact_feature_health(model: VirdoModel, data: TrainingData) -> list[str]:
    """Problems of the contact features c over each object's training contact sets, one line each: units that
    are dead (c = 0 for every BC: a ReLU unit whose pre-activation is negative everywhere) or constant (std
    below 1e-6 of the features' scale: c then carries no contact information). Empty when healthy."""
    problems: list[str] = []
    k = model.config.contact_dim
    for i, obj in enumerate(model.objects):
        sets = [s.contact_points for s in data.train if s.object_index == i and s.contact_points is not None]
        if len(sets) < 2:
            continue
        with torch.no_grad():
            codes = np.stack([model.contact_feature(torch.as_tensor(q)[None])[0].double().numpy() for q in sets])
        std = codes.std(axis=0)
        scale = max(float(np.abs(codes).max()), 1e-12)
        dead = [j for j in range(k) if np.all(codes[:, j] == 0.0)]
        flat = [j for j in range(k) if j not in dead and std[j] <= 1e-6 * scale]
        if dead:
            problems.append(f"object {obj.name!r}: contact feature unit(s) {dead} of {k} are dead (0 for all "
                            f"{len(sets)} training BCs)")
        if flat:
            problems.append(f"object {obj.name!r}: contact feature unit(s) {flat} of {k} are constant over the "
                            f"{len(sets)} training BCs (std {', '.join(f'{std[j]:.1e}' for j in flat)})")
    return problems
