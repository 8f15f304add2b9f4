from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration import (
    CalibrationError,
    FTCalibration,
    FTCalibrationError,
    StaticSegmentConfig,
    WrenchCompensator,
    calibrate_ft_from_records,
    find_static_segments,
    identify_ft,
    identify_ft_from_segments,
    rebias,
    tare,
)

G = 9.80665
MASS = 0.85
COM = np.array([0.002, -0.004, 0.062])
F0 = np.array([1.5, -0.7, 3.2])
T0 = np.array([0.05, -0.02, 0.011])

# 8 orientations of the sensor in the gravity frame: gravity along +-x, +-y, +-z of the sensor and 2 oblique
ORIENTATIONS = Rotation.from_euler(
    "xyz",
    [[0, 0, 0], [180, 0, 0], [90, 0, 0], [-90, 0, 0], [0, 90, 0], [0, -90, 0], [45, 30, 10], [-30, 60, 120]],
    degrees=True,
)


def wrench_at(rot: Rotation, rng: np.random.Generator, n: int, *, noise_N: float = 0.05, noise_Nm: float = 0.003):
    g_s = rot.inv().apply(np.array([0.0, 0.0, -G]))
    f = F0 + MASS * g_s
    t = T0 + np.cross(COM, MASS * g_s)
    return f + rng.normal(0, noise_N, (n, 3)), t + rng.normal(0, noise_Nm, (n, 3))


def synthetic_stream(rots: Rotation, *, rate_hz: int = 200, hold_s: float = 1.5, move_s: float = 1.0, seed: int = 0):
    """A log: hold each orientation, then move (slerp) to the next; a contact-free payload with noise."""
    rng = np.random.default_rng(seed)
    dt = 1e9 / rate_hz
    stamps, F, T, R = [], [], [], []
    t = 0.0
    for i in range(len(rots)):
        n_hold = int(hold_s * rate_hz)
        f, tq = wrench_at(rots[i], rng, n_hold)
        for k in range(n_hold):
            stamps.append(t)
            F.append(f[k])
            T.append(tq[k])
            R.append(rots[i].as_quat())
            t += dt
        if i + 1 < len(rots):
            n_move = int(move_s * rate_hz)
            rel = (rots[i].inv() * rots[i + 1]).as_rotvec()
            for k in range(n_move):
                r = rots[i] * Rotation.from_rotvec(rel * (k + 1) / n_move)
                f1, t1 = wrench_at(r, rng, 1)
                # moving: dynamic forces on top
                f1 = f1 + rng.normal(0, 0.5, (1, 3))
                stamps.append(t)
                F.append(f1[0])
                T.append(t1[0])
                R.append(r.as_quat())
                t += dt
    return np.array(stamps, dtype=np.int64), np.array(F), np.array(T), Rotation.from_quat(np.array(R))


def test_identify_bias_mass_and_com_from_an_automatic_segmentation() -> None:
    stamps, F, T, R = synthetic_stream(ORIENTATIONS)
    segs = find_static_segments(stamps, F, T, rotations=R)
    assert len(segs) == len(ORIENTATIONS)
    for s, r in zip(segs, ORIENTATIONS, strict=True):
        assert s.rotation is not None
        assert (s.rotation.inv() * r).magnitude() < 1e-6
        assert s.stop_ns - s.start_ns >= 500_000_000
    cal = identify_ft_from_segments(segs, frame="ft_sensor", gravity_frame="base")
    assert abs(cal.mass_kg - MASS) / MASS < 0.01
    assert np.max(np.abs(cal.bias_force_N - F0)) < 0.02
    assert np.max(np.abs(cal.bias_torque_Nm - T0)) < 0.002
    assert np.linalg.norm(cal.com_m - COM) < 0.002
    assert cal.n_segments == 8
    assert cal.n_orientations == 8
    assert cal.frame == "ft_sensor"
    assert cal.condition_number < 100
    # compensation leaves only noise for a payload-only reading, and recovers a contact load
    comp = WrenchCompensator(cal)
    rng = np.random.default_rng(9)
    r = Rotation.from_euler("xyz", [20, -40, 70], degrees=True)
    f, t = wrench_at(r, rng, 1, noise_N=0.0, noise_Nm=0.0)
    contact = np.array([0.0, 2.0, -1.0])
    lever = np.array([0.0, 0.0, 0.15])
    w = comp.contact_wrench(f[0] + contact, t[0] + np.cross(lever, contact), r.as_matrix())
    np.testing.assert_allclose(w.force_N, contact, atol=0.03)
    np.testing.assert_allclose(w.torque_Nm, np.cross(lever, contact), atol=0.004)
    # batched
    wb = comp.contact_wrench(np.tile(f[0], (3, 1)), np.tile(t[0], (3, 1)), Rotation.concatenate([r, r, r]))
    assert wb.force_N.shape == (3, 3)
    assert np.max(np.abs(wb.force_N)) < 0.03


def test_two_orientations_give_the_clear_error() -> None:
    stamps, F, T, R = synthetic_stream(ORIENTATIONS[:2])
    segs = find_static_segments(stamps, F, T, rotations=R)
    assert len(segs) == 2
    with pytest.raises(FTCalibrationError, match=r"found 2: record 4 more"):
        identify_ft_from_segments(segs)
    with pytest.raises(FTCalibrationError, match=r"found 0: record 6 more"):
        identify_ft_from_segments([])


def test_yaw_only_orientations_are_rejected_as_ill_conditioned() -> None:
    rots = Rotation.from_euler("z", [[a] for a in range(0, 360, 45)], degrees=True)
    rng = np.random.default_rng(1)
    F = np.stack([wrench_at(r, rng, 1)[0][0] for r in rots])
    T = np.stack([wrench_at(r, rng, 1)[1][0] for r in rots])
    with pytest.raises(FTCalibrationError, match="found 1"):
        identify_ft(rots, F, T)
    with pytest.raises(FTCalibrationError, match="ill-conditioned"):
        identify_ft(rots, F, T, min_orientations=1)


def test_static_segments_ignore_motion_of_the_sensor() -> None:
    # a constant wrench while the sensor rotates slowly is not static when orientations are given
    n = 400
    stamps = np.arange(n, dtype=np.int64) * 5_000_000
    F = np.zeros((n, 3))
    T = np.zeros((n, 3))
    rots = Rotation.from_euler("x", [[a] for a in np.linspace(0, 40, n)], degrees=True)
    assert len(find_static_segments(stamps, F, T)) == 1
    assert find_static_segments(stamps, F, T, rotations=rots) == []
    with pytest.raises(Exception, match="shape"):
        find_static_segments(stamps, F[:10], T)


def test_tare_uses_the_first_static_stretch() -> None:
    rng = np.random.default_rng(5)
    n = 600
    stamps = np.arange(n, dtype=np.int64) * 5_000_000  # 200 Hz, 3 s
    F = np.tile([1.0, 2.0, -8.0], (n, 1)) + rng.normal(0, 0.02, (n, 3))
    T = np.tile([0.1, 0.0, 0.02], (n, 1)) + rng.normal(0, 0.001, (n, 3))
    F[300:] += np.linspace(0, 5, 300)[:, None] * np.array([0.0, 0.0, 1.0])  # contact load ramps up
    cal = tare(stamps, F, T, frame="ft", config=StaticSegmentConfig(min_duration_ns=500_000_000))
    np.testing.assert_allclose(cal.bias_force_N, [1.0, 2.0, -8.0], atol=0.01)
    w = WrenchCompensator(cal).contact_wrench(F[-1], T[-1])
    assert abs(w.force_N[2] - 5.0) < 0.1
    with pytest.raises(Exception, match="no static stretch"):
        tare(stamps, rng.normal(0, 3.0, (n, 3)), T)


def test_rebias_keeps_the_payload() -> None:
    cal = FTCalibration(bias_force_N=F0, bias_torque_Nm=T0, mass_kg=MASS, com_m=COM)
    drift = np.array([0.3, -0.1, 0.2])
    r = ORIENTATIONS[6]
    f, t = wrench_at(r, np.random.default_rng(0), 1, noise_N=0.0, noise_Nm=0.0)
    new = rebias(cal, r, f[0] + drift, t[0])
    np.testing.assert_allclose(new.bias_force_N, F0 + drift, atol=1e-9)
    assert new.mass_kg == MASS
    with pytest.raises(Exception, match="needs the sensor orientation"):
        WrenchCompensator(cal).contact_wrench(f[0], t[0])


@dataclass(frozen=True)
class WrenchRec:
    header_stamp_ns: int
    force: np.ndarray
    torque: np.ndarray
    frame_id: str = "ft_sensor"


@dataclass(frozen=True)
class TFRec:
    parent: str
    child: str
    translation: np.ndarray
    quaternion_xyzw: np.ndarray
    header_stamp_ns: int
    static: bool = False


def records(rots: Rotation):
    stamps, F, T, R = synthetic_stream(rots, rate_hz=100)
    wr = [WrenchRec(int(s), f, t) for s, f, t in zip(stamps, F, T, strict=True)]
    # TF: world -> flange (dynamic, at 50 Hz) -> ft_sensor (static, identity rotation offset)
    tf = [TFRec("flange", "ft_sensor", np.array([0.0, 0.0, 0.05]), np.array([0.0, 0.0, 0.0, 1.0]), 0, True)]
    for i in range(0, len(stamps), 2):
        tf.append(TFRec("world", "flange", np.array([0.4, 0.0, 0.6]), R[i].as_quat(), int(stamps[i])))
    return wr, tf


def test_calibrate_ft_from_records() -> None:
    wr, tf = records(ORIENTATIONS)
    res = calibrate_ft_from_records(wr, tf)
    cal = res.calibration
    assert cal.frame == "ft_sensor"
    assert cal.gravity_frame == "world"
    assert res.n_samples == len(wr)
    assert len(res.segments) == 8
    assert abs(cal.mass_kg - MASS) / MASS < 0.01
    assert np.max(np.abs(cal.bias_force_N - F0)) < 0.02
    wr2, tf2 = records(ORIENTATIONS[:2])
    with pytest.raises(FTCalibrationError, match="found 2: record 4 more"):
        calibrate_ft_from_records(wr2, tf2)
    with pytest.raises(CalibrationError, match="'nowhere' is not in the TF tree"):
        calibrate_ft_from_records(wr2, tf2, sensor_frame="nowhere")
