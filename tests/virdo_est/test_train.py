"""Training tests: the CPU smoke training on analytic shapes (and a broken loss failing it), resumability,
early stopping, outputs, and the dataset adapter."""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_train_shapes import analytic_data, heldout_sdf_error

import virdo_est.train as train_mod
import virdo_est.training.loop as loop_mod
import virdo_est.training.losses as losses_mod
from virdo_est.errors import ConfigError, DatasetError, ModelFileError
from virdo_est.model import HyperNetConfig, HypoNetConfig, ModelConfig, ObjectInfo, PointNetConfig, VirdoModel
from virdo_est.model.io import load_model
from virdo_est.model.losses import LossWeights
from virdo_est.train import (
    EpochRecord,
    Scene,
    StageConfig,
    TrainConfig,
    TrainingData,
    ValidationConfig,
    output_paths,
    train,
    training_data_from_dataset,
    write_loss_curves,
)
from virdo_est.training.data import _make_batch

# The stated accuracy of the smoke training (normalised units; the shapes span ~1.1): on held-out forces,
# mean |s| on the true deformed surface < 2e-3 and at most half of what the same model gives with D
# switched off; mean |s − s*| over held-out near-surface points (|s*| < 0.1) < 0.015. (Measured, seeds 0/1:
# surface 4e-4 / 1.2e-3 against 4.8e-3 / 6.7e-3 without D; near 0.008 / 0.007.)
SURFACE_TOL = 2e-3
NEAR_TOL = 0.015


def smoke_config(*, nominal_epochs: int = 600, deform_epochs: int = 60) -> TrainConfig:
    model = ModelConfig(
        object_net=HypoNetConfig(hidden=32),
        deform_net=HypoNetConfig(hidden=32),
        object_hyper=HyperNetConfig(hidden=32),
        deform_hyper=HyperNetConfig(hidden=32),
        pointnet=PointNetConfig(tnet_shared=(32, 64), tnet_fc=(32,)),
        profile_name="smoke",
    )
    # on-surface weight 1e5: on these shapes it reaches a 10× lower on-surface error than the shipped 3e4
    # (CPU_SDF_WEIGHT, chosen for the thin built-in tools); the test is about the training machinery
    losses = LossWeights(sdf=1e5)
    return TrainConfig(
        model=model,
        nominal=StageConfig(
            epochs=nominal_epochs, lr=1e-3, scenes_per_step=2, points_per_scene=1000, val_every=100, losses=losses
        ),
        deform=StageConfig(
            epochs=deform_epochs, lr=1e-3, scenes_per_step=4, points_per_scene=800, val_every=20, losses=losses
        ),
        validation=ValidationConfig(resolution=32, max_scenes=2),
        checkpoint_every=1000,
    )


def _without_deformation(model: VirdoModel) -> VirdoModel:
    """The same model with D switched off (s = O(x)): the baseline a working D must beat."""

    class NoD:
        def __getattr__(self, name: str) -> object:
            return getattr(model, name)

        def sdf_deformed(self, x: torch.Tensor, theta_o: object, theta_d: object) -> torch.Tensor:
            return model.sdf_nominal(x, theta_o)  # type: ignore[arg-type]

    return NoD()  # type: ignore[return-value]


@pytest.fixture(scope="module")
def data() -> TrainingData:
    return analytic_data(0)


def test_smoke_training_reaches_stated_sdf_error(data: TrainingData) -> None:
    result = train(data, config=smoke_config(), progress=False)
    near, surface = heldout_sdf_error(result.model, data)
    _, surface_no_d = heldout_sdf_error(_without_deformation(result.model), data)
    assert near < NEAR_TOL, near
    assert surface < SURFACE_TOL, surface
    assert surface < 0.5 * surface_no_d, (surface, surface_no_d)
    assert math.isfinite(result.best_val["nominal"])
    assert result.best_val["deform"] < 0.01
    # the deformation stage's validation metric (mean |s| on the validation scenes' true deformed surfaces)
    # sees the deformation: the trained D gives less than half of what the same model gives without D (the
    # reconstruction CD could not: its floor is the marching-cubes grid, coarser than these deformations)
    cfg = smoke_config()
    with_d = train_mod.validate(result.model, "deform", data, cfg, 0)
    without_d = train_mod.validate(_without_deformation(result.model), "deform", data, cfg, 0)
    assert with_d < 0.5 * without_d, (with_d, without_d)
    assert result.epochs_run == {"nominal": 600, "deform": 60}
    # O and α were frozen in stage 2: the object module equals the stage-1 result (checked via history CD)
    assert [r.stage for r in result.history].count("deform") == 60
    # this small ReLU model kills contact-feature units on these shapes: the end-of-training check names them
    assert result.warnings
    assert all("contact feature unit(s)" in w and "dead" in w for w in result.warnings)
    assert {w.split("'")[1] for w in result.warnings} <= {"sphere", "box"}


def test_leaky_contact_features_cannot_die(data: TrainingData) -> None:
    """The fc1 pre-activations of every contact set pushed negative (what kills ReLU units in training):
    ReLU features are all 0 and the health check says so; leaky ones still vary with the contact."""
    for act, dead in (("relu", True), ("leaky_relu", False)):
        cfg = dataclasses.replace(smoke_config().model, contact_activation=act)
        model = VirdoModel(cfg, data.objects)
        with torch.no_grad():
            model.force.fc1.bias.fill_(-5.0)
        problems = train_mod.contact_feature_health(model, data)
        assert bool(problems) == dead, problems


def test_broken_loss_fails_the_smoke_training(data: TrainingData, monkeypatch: pytest.MonkeyPatch) -> None:
    good = losses_mod.sdf_terms

    def broken(s: torch.Tensor, grad: torch.Tensor | None, **kw: object) -> dict[str, torch.Tensor]:
        kw["gt"] = -kw["gt"]  # type: ignore[operator]  # inside and outside swapped
        return good(s, grad, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(losses_mod, "sdf_terms", broken)
    result = train(data, config=smoke_config(), progress=False)
    near, surface = heldout_sdf_error(result.model, data)
    assert not (near < NEAR_TOL and surface < SURFACE_TOL), (near, surface)


def _tiny(epochs: int = 4) -> TrainConfig:
    cfg = smoke_config(nominal_epochs=epochs, deform_epochs=epochs)
    return dataclasses.replace(
        cfg,
        nominal=dataclasses.replace(cfg.nominal, val_every=2, points_per_scene=200),
        deform=dataclasses.replace(cfg.deform, val_every=2, points_per_scene=200),
        validation=ValidationConfig(resolution=16, max_scenes=1),
        checkpoint_every=1,
    )


def _small_data(data: TrainingData) -> TrainingData:
    return dataclasses.replace(data, train=data.train[::5], val=data.val[:2])


@pytest.mark.parametrize("stop_at", [("nominal", 1), ("deform", 2)])
def test_resume_continues_exactly(data: TrainingData, tmp_path: Path, stop_at: tuple[str, int]) -> None:
    small = _small_data(data)
    ref = train(small, config=_tiny(), progress=False)
    ckpt = tmp_path / "run.ckpt.safetensors"

    class StopTrainingError(Exception):
        pass

    def interrupt(record: EpochRecord) -> None:
        if (record.stage, record.epoch) == stop_at:
            raise StopTrainingError

    with pytest.raises(StopTrainingError):
        train(small, config=_tiny(), checkpoint=ckpt, progress=False, on_epoch=interrupt)
    assert ckpt.is_file()
    resumed = train(small, config=_tiny(), checkpoint=ckpt, resume=True, progress=False)
    ref_state = ref.model.state_dict()
    for name, value in resumed.model.state_dict().items():
        assert torch.equal(value, ref_state[name]), name
    assert [(r.stage, r.epoch) for r in resumed.history] == [(r.stage, r.epoch) for r in ref.history]
    assert [r.loss for r in resumed.history] == [r.loss for r in ref.history]


def test_resume_refuses_other_config_and_bad_checkpoint(data: TrainingData, tmp_path: Path) -> None:
    small = _small_data(data)
    ckpt = tmp_path / "c.safetensors"
    train(small, config=_tiny(2), checkpoint=ckpt, progress=False)
    other = dataclasses.replace(_tiny(2), seed=1)
    with pytest.raises(ConfigError, match=r"another training config .*seed"):
        train(small, config=other, checkpoint=ckpt, resume=True, progress=False)
    # more epochs is allowed (extends a run)
    longer = dataclasses.replace(_tiny(2), deform=dataclasses.replace(_tiny(2).deform, epochs=3))
    res = train(small, config=longer, checkpoint=ckpt, resume=True, progress=False)
    assert res.epochs_run == {"nominal": 2, "deform": 3}
    assert [(r.stage, r.epoch) for r in res.history][-2:] == [("deform", 1), ("deform", 2)]
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 20)
    with pytest.raises(ModelFileError, match=r"bad\.safetensors: corrupt checkpoint"):
        train(small, config=_tiny(2), checkpoint=bad, resume=True, progress=False)
    with pytest.raises(ModelFileError, match="no checkpoint to resume from"):
        train(small, config=_tiny(2), checkpoint=tmp_path / "none.safetensors", resume=True, progress=False)


def test_early_stop_on_validation_cd(data: TrainingData, monkeypatch: pytest.MonkeyPatch) -> None:
    cds = iter([5.0, 4.0, 3.97, 3.5, 3.6, 3.5, 3.49, 1.0, 1.0])
    seen: list[dict[str, torch.Tensor]] = []

    def fake_validate(model: VirdoModel, stage: str, *args: object) -> float:
        seen.append({k: v.clone() for k, v in model.state_dict().items()})
        return next(cds)

    monkeypatch.setattr(loop_mod, "validate", fake_validate)
    cfg = _tiny(50)
    cfg = dataclasses.replace(cfg, nominal=dataclasses.replace(cfg.nominal, val_every=1, patience=3),
                              deform=dataclasses.replace(cfg.deform, epochs=1))
    res = train(_small_data(data), config=cfg, progress=False)
    # 3.97 is not 1 % better than 4.0; 3.5 is; then 3.6, 3.5, 3.49 fail → stop after the 7th epoch
    assert res.epochs_run["nominal"] == 7
    assert res.stopped_early["nominal"]
    assert res.best_val["nominal"] == 3.5
    # the model keeps the weights of the best validation (epoch 4), not the last ones
    best, last = seen[3], seen[6]
    name = "object_hyper.nets.0.2.weight"
    assert not torch.equal(best[name], last[name])
    assert torch.equal(res.model.state_dict()[name], best[name])


def test_loss_curves_and_output_paths(data: TrainingData, tmp_path: Path) -> None:
    res = train(_small_data(data), config=_tiny(2), progress=False)
    paths = output_paths(tmp_path / "m.safetensors")
    assert paths["csv"].name == "m.losses.csv"
    write_loss_curves(res.history, paths["csv"], paths["png"])
    lines = paths["csv"].read_text().splitlines()
    header = lines[0].split(",")
    assert header[:5] == ["stage", "epoch", "steps", "seconds", "loss"]
    assert {"sdf", "inter", "normal", "chamfer", "correction", "val"} <= set(header)
    assert len(lines) == 1 + 4
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


class _FakeObject:
    def __init__(self, name: str, scene: Scene) -> None:
        self.name = name
        self.center_m = np.array([0.5, 0.0, 0.0])
        self.scale_m = 0.1
        self._scene = scene

    def nominal(self) -> dict[str, np.ndarray]:
        s = self._scene
        return {
            "query_points": s.query_points,
            "query_sdf": s.query_sdf,
            "query_on_surface": s.query_on_surface,
            "query_normals": s.query_normals,
            "surface_nodes": s.surface_nodes,
            "surface_normals": s.surface_nodes,
            "mesh_vertices_m": np.array([[0.5, 0, 0], [0.6, 0, 0], [0.5, 0.1, 0]]),
            "mesh_faces": np.array([[0, 1, 2]], dtype=np.int32),
        }


class _FakeBC:
    def __init__(self, obj: str, bc: int, split: str, scene: Scene) -> None:
        self.object, self.bc, self.split, self._scene = obj, bc, split, scene
        self.reaction_N = scene.reaction_N
        self.load_N = -np.asarray(scene.reaction_N)

    def arrays(self) -> dict[str, np.ndarray]:
        s = self._scene
        return {
            "query_points": s.query_points,
            "query_sdf": s.query_sdf,
            "query_on_surface": s.query_on_surface,
            "query_normals": s.query_normals,
            "surface_nodes": s.surface_nodes,
            "contact_points": s.contact_points,
            "reaction_N": s.reaction_N,
        }  # type: ignore[dict-item]


def test_dataset_adapter_maps_documented_arrays(data: TrainingData) -> None:
    class FakeDataset:
        def __init__(self, bcs: list[_FakeBC]) -> None:
            self.objects = [_FakeObject("sphere", data.nominal[0]), _FakeObject("box", data.nominal[1])]
            self.bcs = bcs

    fake = FakeDataset([
        _FakeBC("sphere", 0, "train", data.train[0]), _FakeBC("box", 3, "test", data.val[-1]),
        _FakeBC("box", 1, "train", data.train[-1]),
    ])
    assert training_data_from_dataset(fake).val == []  # by default the test split stays unseen
    td = training_data_from_dataset(fake, val_split="test")
    assert [o.name for o in td.objects] == ["sphere", "box"]
    # mesh converted to the normalised frame: (x_m - center) / scale
    assert np.allclose(td.objects[0].mesh_vertices[1], [1.0, 0.0, 0.0])
    assert len(td.train) == 2
    assert len(td.val) == 1
    assert td.train[1].object_index == 1
    assert td.train[1].name == "box/bc_001"
    assert np.array_equal(td.train[0].contact_points, data.train[0].contact_points)  # type: ignore[arg-type]

    with pytest.raises(DatasetError, match="unknown object 'spoon'"):
        training_data_from_dataset(FakeDataset([_FakeBC("spoon", 0, "train", data.train[0])]))


def test_scene_validation_errors(data: TrainingData) -> None:
    s = data.train[0]
    with pytest.raises(DatasetError, match=r"query_sdf must have shape \(4000,\)"):
        dataclasses.replace(s, query_sdf=s.query_sdf[:10])
    with pytest.raises(DatasetError, match="both be given or both be None"):
        dataclasses.replace(s, reaction_N=None)
    with pytest.raises(DatasetError, match="no on-surface query point"):
        dataclasses.replace(s, query_on_surface=np.zeros_like(s.query_on_surface))
    with pytest.raises(DatasetError, match="one nominal scene per object"):
        TrainingData(objects=data.objects, nominal=data.nominal[:1], train=[])


def test_train_config_round_trip_and_profiles() -> None:
    cfg = TrainConfig.for_profile("cpu")
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.model == ModelConfig.profile("cpu")
    quick = TrainConfig.for_profile("cpu", quick=True)
    assert quick.nominal.epochs < cfg.nominal.epochs
    paper = TrainConfig.for_profile("paper")
    assert paper.nominal.lr == 1e-4
    assert paper.deform.lr == 5e-5
    assert paper.deform.losses.sdf == 6e6
    with pytest.raises(ConfigError, match=r"train\.nominal: unknown key 'lr2'"):
        TrainConfig.from_dict({"nominal": {"lr2": 1}})


def test_saved_trained_model_loads(data: TrainingData, tmp_path: Path) -> None:
    from virdo_est.model.io import save_model

    res = train(_small_data(data), config=_tiny(2), progress=False)
    path = save_model(res.model, tmp_path / "t.safetensors", metadata={"best": res.best_val["deform"]})
    m = load_model(path)
    assert m.object_names == ["sphere", "box"]
    assert torch.equal(m.u_mean, res.model.u_mean)


@pytest.mark.parametrize("unfreeze", [False, True])
def test_stage2_freezes_object_module_unless_asked(data: TrainingData, unfreeze: bool) -> None:
    snapshots: dict[str, dict[str, torch.Tensor]] = {}
    real_validate = train_mod.validate

    def spy(model: VirdoModel, stage: str, *args: object) -> float:
        snapshots[stage] = {k: v.clone() for k, v in model.state_dict().items()}
        return 1.0 if stage == "nominal" else real_validate(model, stage, *args)  # type: ignore[arg-type]

    cfg = dataclasses.replace(_tiny(2), unfreeze_object=unfreeze, object_lr=1e-2)
    cfg = dataclasses.replace(cfg, nominal=dataclasses.replace(cfg.nominal, val_every=2))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop_mod, "validate", spy)
        res = train(_small_data(data), config=cfg, progress=False)
    after = res.model.state_dict()
    end_of_stage1 = snapshots["nominal"]
    obj_keys = [k for k in after if k.startswith(("object_hyper.", "object_codes."))]
    force_keys = [k for k in after if k.startswith(("force.", "deform_hyper."))]
    changed_obj = any(not torch.equal(after[k], end_of_stage1[k]) for k in obj_keys)
    assert changed_obj == unfreeze
    assert any(not torch.equal(after[k], end_of_stage1[k]) for k in force_keys)


def test_validation_cd_oracle_on_spheres() -> None:
    from virdo_est.train import reconstruction_cd

    rng = np.random.default_rng(0)
    truth = rng.normal(size=(3000, 3))
    truth = 0.5 * truth / np.linalg.norm(truth, axis=1, keepdims=True)

    def cd(radius: float) -> float:
        return reconstruction_cd(lambda x: x.norm(dim=-1) - radius, truth, resolution=64, max_points=4000,
                                 rng=np.random.default_rng(1))

    base = cd(0.5)
    assert base < 1e-3  # sampling floor of 3000 random points on the sphere
    # a 0.02 larger sphere adds ≈ 0.02² in each direction
    assert cd(0.52) - base == pytest.approx(2 * 0.02**2, rel=0.25)
    # a 0.02-thick plate (the thinnest built-in tool) is missed at 64 but found at the default 128; an SDF
    # with no zero set gives inf
    def plate(res: int) -> float:
        return reconstruction_cd(lambda x: x[..., 2].abs() - 0.01, truth, resolution=res, max_points=500,
                                 rng=np.random.default_rng(1))

    assert plate(64) == math.inf
    assert ValidationConfig().resolution == 128
    assert math.isfinite(plate(128))
    assert reconstruction_cd(lambda x: x.norm(dim=-1) + 1.0, truth, resolution=16, max_points=100,
                             rng=rng) == math.inf
    # the "not formed yet" gate: positive at every known-inside point → inf (without meshing); a sphere
    # that does contain them passes the gate
    inside = rng.uniform(-0.2, 0.2, size=(50, 3)).astype(np.float32)
    assert reconstruction_cd(lambda x: x.norm(dim=-1) + 1e-3, truth, resolution=64, max_points=100, rng=rng,
                             inside_points=inside) == math.inf
    assert math.isfinite(reconstruction_cd(lambda x: x.norm(dim=-1) - 0.5, truth, resolution=64,
                                           max_points=100, rng=rng, inside_points=inside))
    # a field that is flat near 0 (an untrained model) is "not formed" even though it changes sign
    assert reconstruction_cd(lambda x: 1e-3 * (x.norm(dim=-1) - 0.5), truth, resolution=64, max_points=100,
                             rng=rng) == math.inf



def test_a_small_dataset_gets_the_steps_and_validation_spacing_of_a_large_one(
    data: TrainingData, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``min_steps`` raises the epoch cap of a stage with few scenes (where it has held-out validation scenes),
    ``val_every_steps`` spaces its validations in optimiser steps: 4500 steps and 300 between validations give
    8 scenes (2 steps an epoch) what 150 epochs of the built-in 120 scenes have."""
    deform = TrainConfig.for_profile("cpu").deform
    assert deform.schedule(120) == (150, 10)
    assert deform.schedule(8) == (2250, 150)
    assert deform.schedule(18) == (900, 60)  # 5 steps an epoch
    assert deform.schedule(8, held_out=False) == (150, 150)  # no held-out scenes: the epoch cap alone
    assert deform.schedule(18, held_out=False) == (150, 60)
    quick = TrainConfig.for_profile("cpu", quick=True).deform
    assert quick.schedule(8) == (quick.epochs, quick.val_every)
    # the loop follows the schedule: 2 scenes at 1 per step (2 steps an epoch), 2 epochs but 6 steps → 3 epochs;
    # validations at least 3 steps apart → every 2nd epoch (after 4 steps) and after the last
    seen: list[tuple[str, int]] = []

    def fake_validate(model: VirdoModel, stage: str, d: object, c: object, epoch: int) -> float:
        seen.append((stage, epoch))
        return 1.0

    monkeypatch.setattr(loop_mod, "validate", fake_validate)
    cfg = _tiny(2)
    cfg = dataclasses.replace(cfg, deform=dataclasses.replace(cfg.deform, scenes_per_step=1, min_steps=6,
                                                              val_every=1, val_every_steps=3))
    small = dataclasses.replace(data, train=data.train[:2], val=data.train[2:3])  # held out: min_steps applies
    res = train(small, config=cfg, progress=False)
    assert res.epochs_run["deform"] == 3
    assert [e for s, e in seen if s == "deform"] == [1, 2]
    assert sum(r.steps for r in res.history if r.stage == "deform") == 6


def test_learning_rate_decays_over_the_stage_and_the_cap_is_no_early_stop(
    data: TrainingData, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``lr_final_rel``: the optimiser's learning rate in each epoch is the half cosine from ``lr`` to
    ``lr_final_rel × lr`` over the stage's epoch cap (read off Adam's param group as each step takes it); a
    stage that runs to its cap is not "stopped early" even where its last validation used up the patience."""
    assert TrainConfig.for_profile("cpu").deform.lr_final_rel < 1  # the shipped stage 2 decays
    with pytest.raises(ConfigError, match="lr_final_rel"):
        StageConfig(lr_final_rel=0.0)
    lrs: list[float] = []
    real_step = torch.optim.Adam.step

    def spy(self: torch.optim.Adam, *args: object, **kwargs: object) -> object:
        lrs.append(float(self.param_groups[0]["lr"]))
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", spy)
    vals = iter([3.0, 4.0, 5.0])
    monkeypatch.setattr(loop_mod, "validate", lambda *a: next(vals) if a[1] == "deform" else 1.0)
    cfg = _tiny(2)
    cfg = dataclasses.replace(cfg, deform=dataclasses.replace(cfg.deform, epochs=3, scenes_per_step=1, lr=1e-3,
                                                              lr_final_rel=0.1, val_every=1, patience=2))
    small = dataclasses.replace(data, train=data.train[:2], val=data.val[:1])
    res = train(small, config=cfg, progress=False)
    deform_lrs = lrs[-6:]  # 3 epochs × 2 steps
    assert deform_lrs == pytest.approx([1e-3, 1e-3, 5.5e-4, 5.5e-4, 1e-4, 1e-4])
    assert res.epochs_run["deform"] == 3  # two bad validations (4.0, 5.0) used up the patience at the cap
    assert not res.stopped_early["deform"]


def test_correspondence_validation_is_the_deformation_fields_error_at_the_nodes(
    data: TrainingData, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``deform_metric="correspondence"``: the mean distance of x + D(x) from each deformed node's nominal node
    (``"deflection"``: at the most displaced nodes, relative to their displacement) — 0 where D maps every node
    home, the mean true displacement where D is zero, half of it where D goes half
    the way (a tangential displacement, which the on-surface |s| cannot see, counts the same). Exact up to
    float32 rounding (1e-6 of displacements ~0.05)."""
    from virdo_est.training.validation import validate

    obj = 0
    nominal = data.nominal[obj]
    rng = np.random.default_rng(3)
    d = rng.normal(0, 0.03, nominal.surface_nodes.shape).astype(np.float32)  # a displacement per node
    scene = dataclasses.replace(data.val[obj], object_index=obj, surface_nodes=nominal.surface_nodes + d)
    small = dataclasses.replace(data, val=[scene])
    cfg = dataclasses.replace(_tiny(1), validation=ValidationConfig(deform_metric="correspondence"))
    model = train(_small_data(data), config=_tiny(1), progress=False).model
    defl = dataclasses.replace(_tiny(1), validation=ValidationConfig(deform_metric="deflection"))
    for frac in (1.0, 0.0, 0.5):
        monkeypatch.setattr(model, "deformation", lambda x, theta, frac=frac: -frac * torch.from_numpy(d)[None])
        want = (1.0 - frac) * float(np.linalg.norm(d, axis=1).mean())
        assert validate(model, "deform", small, cfg, 0) == pytest.approx(want, abs=1e-6)
        # "deflection": the same error relative to the displacement, at the most displaced nodes: 1 − frac
        assert validate(model, "deform", small, defl, 0) == pytest.approx(1.0 - frac, abs=1e-5)
    # only the most displaced nodes count: an error at the others leaves it unchanged
    small_d = np.linalg.norm(d, axis=1) < np.quantile(np.linalg.norm(d, axis=1), 0.5)
    off = np.where(small_d[:, None], d, 0.0).astype(np.float32)  # D wrong (zero) at the least displaced half
    monkeypatch.setattr(model, "deformation", lambda x, theta: -torch.from_numpy(d - off)[None])
    assert validate(model, "deform", small, defl, 0) == pytest.approx(0.0, abs=1e-6)
    assert validate(model, "deform", small, cfg, 0) > 1e-3
    bad = dataclasses.replace(small, val=[dataclasses.replace(scene, surface_nodes=scene.surface_nodes[:-1])])
    with pytest.raises(ConfigError, match="same nodes in the same order"):
        validate(model, "deform", bad, cfg, 0)


def test_estimate_validation_is_the_deflection_error_of_the_code_solved_from_the_surface() -> None:
    """``deform_metric="estimate"``: c solved from a scene's surface (cold, from the training codes, the true
    force), its deflection at the most displaced nodes against the scene's. A scene the model makes itself — at a
    training code, or at a code between them — comes back within 3 % / 5 % (the LM's tight tolerance and the
    prior's pull); one displaced twice as far, or half as far, as the model can at that force comes back with
    about half / all of it missing (this model's D hardly changes with c: its codes' std is 0.002)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_estimator import U, make_model

    from virdo_est.training.validation import estimated_deflection_error, validate

    model = make_model()
    p = np.asarray(model.objects[0].mesh_vertices, np.float32)
    rng = np.random.default_rng(0)
    contacts = [p[rng.choice(len(p), 12, replace=False)] for _ in range(4)]

    def scene(nodes: np.ndarray, q: np.ndarray | None, name: str) -> Scene:
        n = nodes / np.linalg.norm(nodes, axis=1, keepdims=True)
        return Scene(0, nodes, np.zeros(len(nodes)), np.ones(len(nodes), bool), n, nodes, contact_points=q,
                     reaction_N=None if q is None else U.astype(float), name=name)

    def deformed(c: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            theta = model.deform_params_from_contact(c, torch.from_numpy(U.astype(np.float32))[None], [0])
            return model.deformed_positions(torch.from_numpy(p)[None], theta)[0][0].numpy()

    with torch.no_grad():
        codes = torch.cat([model.contact_feature(torch.from_numpy(q)[None]) for q in contacts])
    data = TrainingData(objects=model.objects, nominal=[scene(p, None, "nominal")],
                        train=[scene(deformed(codes[i : i + 1]), q, f"bc{i}") for i, q in enumerate(contacts)])
    y0 = data.train[0].surface_nodes
    between = deformed((codes.mean(0) + 0.5 * codes.std(0))[None])
    scenes = [scene(y0, contacts[0], "same"), scene(between, contacts[1], "between"),
              scene(p + 2 * (y0 - p), contacts[0], "twice"), scene(p + 0.5 * (y0 - p), contacts[0], "half")]
    same, mid, twice, half = estimated_deflection_error(model, data, scenes, points=100, top=0.1, seed=0)
    assert same < 0.03, same
    assert mid < 0.05, mid
    assert 0.3 < twice < 0.7, twice
    assert half > 0.5, half
    cfg = dataclasses.replace(_tiny(1), validation=ValidationConfig(deform_metric="estimate", estimate_points=100,
                                                                    deflection_top=0.1))
    val = dataclasses.replace(data, val=scenes[:2])
    want = estimated_deflection_error(model, data, scenes[:2], points=100, top=0.1, seed=cfg.seed)
    assert validate(model, "deform", val, cfg, 0) == pytest.approx(float(np.mean(want)), rel=1e-6)
    bad = dataclasses.replace(data, val=[scene(y0[:-1], contacts[0], "short")])
    with pytest.raises(ConfigError, match="same nodes in the same order"):
        validate(model, "deform", bad, cfg, 0)


def test_node_term_is_the_distance_of_each_moved_node_from_its_nominal_node(
    data: TrainingData, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``LossWeights.nodes``: weight × mean ‖y + D(y) − ȳ‖ over the scenes' surface nodes — the full mean
    displacement where D is zero, none where D maps every node home, half where it goes half the way; a scene
    whose nodes are not its nominal shape's (another count) adds nothing. Exact up to float32 rounding (1e-5 of
    displacements ~0.2)."""
    obj = 0
    nominal = data.nominal[obj]
    a = np.deg2rad(30.0)  # the nodes turned about z and stretched: y = A ȳ (a field D(y) = frac (A⁻¹y − y))
    A = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.1]], np.float32)
    moved = nominal.surface_nodes @ A.T
    scene = dataclasses.replace(data.train[obj], object_index=obj, surface_nodes=moved)
    model = VirdoModel(smoke_config().model, data.objects)
    nodes = [s.surface_nodes for s in data.nominal]
    weights = LossWeights(nodes=2.0, nodes_per_scene=len(moved), chamfer=0.0, correction=0.0)
    batch = _make_batch([scene], 100, np.random.default_rng(0))
    inv = torch.from_numpy(np.linalg.inv(A).T.astype(np.float32))

    def field(x: torch.Tensor, theta: object, frac: float) -> torch.Tensor:
        return frac * (x @ inv - x)

    disp = float(np.linalg.norm(moved - nominal.surface_nodes, axis=1).mean())
    for frac in (0.0, 1.0, 0.5):
        monkeypatch.setattr(model, "deformation", functools.partial(field, frac=frac))
        terms = losses_mod.deform_loss(model, batch, weights, nominal_nodes=nodes, rng=np.random.default_rng(1),
                                       object_trainable=False)
        assert float(terms["nodes"]) == pytest.approx(2.0 * (1.0 - frac) * disp, abs=1e-5)
    other = dataclasses.replace(scene, surface_nodes=scene.surface_nodes[:-1])
    batch = _make_batch([other], 100, np.random.default_rng(0))
    terms = losses_mod.deform_loss(model, batch, weights, nominal_nodes=nodes, rng=np.random.default_rng(1),
                                   object_trainable=False)
    assert float(terms["nodes"]) == 0.0
    assert "nodes" not in losses_mod.deform_loss(model, batch, LossWeights(), nominal_nodes=nodes,
                                                 rng=np.random.default_rng(1), object_trainable=False)


def test_node_term_teaches_a_slide_the_surface_cannot_show() -> None:
    """A sphere turned 20° about z under load: its surface and SDF are the nominal ones, only the nodes moved
    (a tangential displacement, as a bent tine's tip slides along its face). Without the node term D has nothing
    to learn and the correspondence error stays at the nodes' mean displacement (0.15); with it (weight 3000, 150
    steps), it falls below half of that. Measured (this seed): 0.150 without, 0.038 with."""
    from test_train_shapes import make_scene

    from virdo_est.training.validation import validate

    rng = np.random.default_rng(5)
    nominal = make_scene("sphere", 0, None, rng, name="sphere/nominal")
    a = np.deg2rad(20.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]], np.float32)
    turned = nominal.surface_nodes @ rot.T
    top = turned[turned[:, 2] > turned[:, 2].max() - 0.08]
    loads = [np.array(v, float) for v in ([0, 0, -1.0], [0, 0, -1.2], [0, 0, -0.8], [0, 0, -1.1])]
    scenes = [dataclasses.replace(nominal, surface_nodes=turned, contact_points=top[rng.choice(len(top), 24)],
                                  reaction_N=u, name=f"sphere/bc{j}") for j, u in enumerate(loads)]
    objects = [ObjectInfo("sphere", np.zeros(3), 0.1, nominal.surface_nodes[:50], np.array([[0, 1, 2]]))]
    sphere = TrainingData(objects=objects, nominal=[nominal], train=scenes, val=scenes[:1])
    mean_disp = float(np.linalg.norm(turned - nominal.surface_nodes, axis=1).mean())
    errors = {}
    for w in (0.0, 3000.0):
        cfg = smoke_config(nominal_epochs=150, deform_epochs=150)
        losses = dataclasses.replace(cfg.deform.losses, nodes=w)
        cfg = dataclasses.replace(cfg, deform=dataclasses.replace(cfg.deform, losses=losses),
                                  validation=ValidationConfig(resolution=32, deform_metric="correspondence"))
        model = train(sphere, config=cfg, progress=False).model
        errors[w] = validate(model, "deform", sphere, cfg, 0)
    assert errors[0.0] > 0.7 * mean_disp, (errors, mean_disp)
    assert errors[3000.0] < 0.5 * mean_disp, (errors, mean_disp)


def test_fold_term_is_the_hinge_on_the_jacobian_determinant_of_the_map_home(data: TrainingData) -> None:
    """``LossWeights.fold``: weight × mean max(0, fold_det − det(I + ∂D/∂y)) over the scenes' surface nodes, the
    Jacobian by forward mode; against det of the Jacobian by reverse-mode autograd, node by node (float32: 1e-4).
    With the threshold above every node's det the hinge is the mean gap; below all of them, 0."""
    obj = 0
    scene = dataclasses.replace(data.train[obj], object_index=obj, surface_nodes=data.nominal[obj].surface_nodes)
    torch.manual_seed(0)
    model = VirdoModel(smoke_config().model, data.objects)
    batch = _make_batch([scene], 100, np.random.default_rng(0))
    with torch.no_grad():
        c = model.contact_feature(batch.Q, batch.Q_mask)
        theta_d = model.deform_params(model.force_code(c, batch.u), batch.obj, batch.u)
    y = torch.from_numpy(scene.surface_nodes[:200]).requires_grad_(True)
    D = model.deformation(y[None], theta_d)[0]
    rows = [torch.autograd.grad(D[:, i].sum(), y, retain_graph=True)[0] for i in range(3)]  # ∂D_i/∂y per node
    det = torch.linalg.det(torch.eye(3) + torch.stack(rows, dim=1)).detach().numpy()
    sub = dataclasses.replace(scene, surface_nodes=scene.surface_nodes[:200])
    batch = _make_batch([sub], 100, np.random.default_rng(0))
    for fold_det, want in ((float(det.max()) + 0.5, float(np.mean(det.max() + 0.5 - det))),
                           (float(det.min()) - 0.1, 0.0)):
        weights = LossWeights(fold=3.0, fold_det=fold_det, nodes_per_scene=200, chamfer=0.0, correction=0.0)
        terms = losses_mod.deform_loss(model, batch, weights, nominal_nodes=[sub.surface_nodes],
                                       rng=np.random.default_rng(1), object_trainable=False)
        assert float(terms["fold"]) == pytest.approx(3.0 * want, abs=1e-4)
        assert "nodes" not in terms
