from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration import (
    CalibrationFile,
    CalibrationFileError,
    CameraSection,
    CropBox,
    CropConfig,
    CropSection,
    ExtrinsicsSection,
    FTCalibration,
    IntrinsicsOverride,
    ObjectSection,
    RigidTransform,
)


def assert_same(a: object, b: object) -> None:
    """Equal dicts, with floats equal to 1e-12 (quaternions are renormalised on load)."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, float):
        assert a == pytest.approx(b, abs=1e-12)
    else:
        assert a == b


def full_file() -> CalibrationFile:
    T = RigidTransform(Rotation.from_euler("xyz", [10, -20, 30], degrees=True), np.array([0.1, -0.2, 0.3]))
    return CalibrationFile(
        camera=CameraSection(IntrinsicsOverride(fx=600.0, cy=241.5, D=(0.1, -0.05, 0.0, 0.0, 0.0)), 1e-3),
        extrinsics=ExtrinsicsSection(
            "base_link", "camera_optical", T, "eye_to_hand", "park+lsq", 25, 0.05, 4e-4
        ),
        ft=FTCalibration(
            bias_force_N=np.array([1.5, -0.7, 3.2]), bias_torque_Nm=np.array([0.05, -0.02, 0.011]),
            mass_kg=0.85, com_m=np.array([0.002, -0.004, 0.062]), frame="ft_sensor",
            gravity_frame="base_link", n_segments=8,
            n_orientations=8, condition_number=12.5, residual_force_N=0.01, residual_torque_Nm=0.001,
        ),
        crop=CropSection(CropBox(np.array([0.1, 0.0, 0.0]), np.array([0.12, 0.05, 0.05]), "gripper"),
                         CropConfig(voxel_m=0.004, outlier_neighbors=12),
                         (CropBox(np.array([0.0, 0.0, 0.02]), np.array([0.04, 0.03, 0.01]), "gripper"),)),
        object=ObjectSection("gripper", T.inverse(), name="spatula", fitness=0.97, inlier_rmse_m=0.0008),
    )  # fmt: skip


def test_round_trip(tmp_path: Path) -> None:
    f = full_file()
    path = f.save(tmp_path / "sub" / "calib.toml")
    g = CalibrationFile.load(path)
    assert_same(g.to_dict(), f.to_dict())
    # a second round trip is exact (text fixed point)
    again = g.save(tmp_path / "again.toml")
    assert CalibrationFile.load(again).to_dict() == g.to_dict()
    assert g.ft is not None
    assert f.ft is not None
    np.testing.assert_array_equal(g.ft.bias_force_N, f.ft.bias_force_N)
    assert g.ft.n_segments == 8
    assert g.ft.frame == "ft_sensor"
    assert g.extrinsics is not None
    np.testing.assert_allclose(g.extrinsics.transform.matrix, full_file().extrinsics.transform.matrix, atol=1e-12)  # type: ignore[union-attr]
    assert g.camera is not None
    assert g.camera.intrinsics.D == (0.1, -0.05, 0.0, 0.0, 0.0)
    assert g.camera.intrinsics.fy is None
    assert g.crop is not None
    assert g.crop.config.outlier_neighbors == 12
    assert len(g.crop.exclude) == 1
    assert g.crop.exclude[0].frame == "gripper"
    np.testing.assert_array_equal(g.crop.exclude[0].half_extent_m, [0.04, 0.03, 0.01])
    text = path.read_text()
    assert "[ft]" in text
    assert "bias_force_N" in text
    assert not list(path.parent.glob("*.tmp"))  # atomic write leaves no temp file
    # an empty file is valid: every section is optional
    (tmp_path / "empty.toml").write_text("")
    assert CalibrationFile.load(tmp_path / "empty.toml") == CalibrationFile()
    # replace one section, keep the others
    h = g.with_section(ft=None)
    assert h.ft is None
    assert h.crop == g.crop


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("[ft]\nbias_force = [0, 0, 0]\n", r"ft\.bias_force: unknown key \(expected one of: bias_force_N"),
        ("[ftt]\n", r"ftt: unknown key \(expected tables camera, extrinsics, ft, crop, object"),
        (
            "[ft]\nbias_force_N = [0, 0]\nbias_torque_Nm = [0, 0, 0]\nmass_kg = 1.0\ncom_m = [0, 0, 0]\n"
            'frame = "s"\nn_segments = 6\n',
            r"ft\.bias_force_N: expected a list of 3 numbers, got \[0, 0\]",
        ),
        (
            '[ft]\nbias_force_N = [0, 0, 0]\nbias_torque_Nm = [0, 0, 0]\ncom_m = [0, 0, 0]\nframe = "s"\n'
            "n_segments = 6\n",
            r"ft\.mass_kg: missing \(expected a number\)",
        ),
        (
            "[ft]\nbias_force_N = [0, 0, 0]\nbias_torque_Nm = [0, 0, 0]\nmass_kg = -1.0\ncom_m = [0, 0, 0]\n"
            'frame = "s"\nn_segments = 6\n',
            r"ft\.mass_kg: expected a finite number >= 0",
        ),
        (
            '[object]\nparent = "g"\ntranslation_m = [0, 0, 0]\nquaternion_xyzw = [0, 0, 0, 3]\n',
            r"object: .*unit",
        ),
        (
            '[crop]\nframe = "g"\ncenter_m = [0, 0, 0]\nhalf_extent_m = [0.1, -1, 0.1]\n',
            r"crop\.half_extent_m",
        ),
        (
            '[crop]\nframe = "g"\ncenter_m = [0, 0, 0]\nhalf_extent_m = [1, 1, 1]\nvoxel_m = "big"\n',
            r"crop\.voxel_m: expected a number, got 'big'",
        ),
        (
            '[crop]\nframe = "g"\ncenter_m = [0, 0, 0]\nhalf_extent_m = [1, 1, 1]\n'
            "[[crop.exclude]]\ncenter_m = [0, 0, 0]\n",
            r"crop\.exclude\[0\]\.half_extent_m: missing \(expected a list of 3 numbers\)",
        ),
        ("[camera]\nfx = true\n", r"camera\.fx: expected a number, got True"),
        ('format = "something-else"\n', r"format: expected 'virdo-est-calibration'"),
        ("version = 7\n", r"version: expected 1, got 7"),
        ("[ft\n", r"not valid TOML"),
    ],
)
def test_bad_keys_name_the_key_and_the_expected_form(tmp_path: Path, text: str, pattern: str) -> None:
    path = tmp_path / "calib.toml"
    path.write_text(text)
    with pytest.raises(CalibrationFileError, match=pattern) as info:
        CalibrationFile.load(path)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CalibrationFileError, match="no such calibration file"):
        CalibrationFile.load(tmp_path / "nope.toml")
