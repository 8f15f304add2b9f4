from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration import CalibrationError, RigidTransform, TFBuffer, TFError


@dataclass(frozen=True)
class Rec:
    parent: str
    child: str
    translation: np.ndarray
    quaternion_xyzw: np.ndarray
    header_stamp_ns: int = 0
    static: bool = False


def rec(parent: str, child: str, T: RigidTransform, stamp: int = 0, *, static: bool = False) -> Rec:
    return Rec(parent, child, T.translation, T.quaternion_xyzw, stamp, static)


def random_transform(rng: np.random.Generator) -> RigidTransform:
    return RigidTransform(Rotation.random(random_state=rng), rng.normal(size=3))


def test_transform_compose_inverse_is_identity() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = random_transform(rng)
        for M in ((T @ T.inverse()).matrix, (T.inverse() @ T).matrix):
            np.testing.assert_allclose(M, np.eye(4), atol=1e-12)
        P = rng.normal(size=(5, 3))
        np.testing.assert_allclose(T.inverse().apply(T.apply(P)), P, atol=1e-12)


def test_transform_matches_homogeneous_matrices() -> None:
    rng = np.random.default_rng(1)
    A, B = random_transform(rng), random_transform(rng)
    np.testing.assert_allclose((A @ B).matrix, A.matrix @ B.matrix, atol=1e-12)
    P = rng.normal(size=(4, 3))
    np.testing.assert_allclose(A.apply(P), (A.matrix @ np.c_[P, np.ones(4)].T).T[:, :3], atol=1e-12)
    np.testing.assert_allclose(RigidTransform.from_matrix(A.matrix).matrix, A.matrix, atol=1e-12)


def test_transform_rejects_bad_input() -> None:
    with pytest.raises(CalibrationError, match="not unit length"):
        RigidTransform.from_quat_xyzw([0, 0, 0], [0, 0, 0, 2.0])
    with pytest.raises(CalibrationError, match="rotation block"):
        RigidTransform.from_matrix(np.diag([1.0, 2.0, 1.0, 1.0]))
    with pytest.raises(CalibrationError, match="translation"):
        RigidTransform(Rotation.identity(), np.array([1.0, np.nan, 0.0]))


def _hand_tree() -> tuple[TFBuffer, dict[str, np.ndarray]]:
    """base -> arm -> gripper (static gripper), base -> camera; hand-written matrices."""
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    T_base_arm = np.array([[c, -s, 0, 1.0], [s, c, 0, 0.0], [0, 0, 1, 0.5], [0, 0, 0, 1]])  # 90 deg about z
    T_arm_grip = np.array([[1, 0, 0, 0.3], [0, 0, -1, 0.0], [0, 1, 0, 0.0], [0, 0, 0, 1.0]])  # 90 deg about x
    T_base_cam = np.array([[1, 0, 0, 0.0], [0, -1, 0, 0.2], [0, 0, -1, 1.5], [0, 0, 0, 1.0]])  # 180 about x
    buf = TFBuffer()
    for t in (0, 1_000_000_000):
        buf.add(rec("base", "arm", RigidTransform.from_matrix(T_base_arm), t))
    buf.add(rec("arm", "gripper", RigidTransform.from_matrix(T_arm_grip), static=True))
    buf.add(rec("/base", "camera", RigidTransform.from_matrix(T_base_cam), static=True))
    return buf, {"base_arm": T_base_arm, "arm_grip": T_arm_grip, "base_cam": T_base_cam}


def test_tf_chain_and_reverse_against_hand_values() -> None:
    buf, M = _hand_tree()
    T = buf.lookup("base", "gripper", 500_000_000)
    # by hand: gripper origin -> arm (0.3, 0, 0) -> base: rotate 90 about z -> (0, 0.3, 0) + (1, 0, 0.5)
    np.testing.assert_allclose(T.apply([0.0, 0.0, 0.0]), [1.0, 0.3, 0.5], atol=1e-12)
    # gripper y axis -> arm z -> base z
    np.testing.assert_allclose(T.apply_vectors([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(T.matrix, M["base_arm"] @ M["arm_grip"], atol=1e-12)
    R = buf.lookup("gripper", "base", 500_000_000)
    np.testing.assert_allclose(R.matrix, np.linalg.inv(M["base_arm"] @ M["arm_grip"]), atol=1e-12)
    # across branches: camera <- gripper
    C = buf.lookup("camera", "gripper", 0)
    np.testing.assert_allclose(C.matrix, np.linalg.inv(M["base_cam"]) @ M["base_arm"] @ M["arm_grip"], atol=1e-12)
    np.testing.assert_allclose(C.apply([0.0, 0.0, 0.0]), [1.0, 0.2 - 0.3, 1.5 - 0.5], atol=1e-12)
    assert buf.root_of("gripper") == "base"
    np.testing.assert_allclose(buf.lookup("arm", "arm", 0).matrix, np.eye(4))


def test_tf_slerp_at_the_midpoint() -> None:
    buf = TFBuffer()
    a = RigidTransform(Rotation.identity(), np.array([0.0, 0.0, 0.0]))
    b = RigidTransform(Rotation.from_euler("z", [[90.0]], degrees=True)[0], np.array([1.0, 2.0, -4.0]))
    buf.add(rec("world", "tool", a, 1_000))
    buf.add(rec("world", "tool", b, 3_000))
    mid = buf.lookup("world", "tool", 2_000)
    np.testing.assert_allclose(mid.translation, [0.5, 1.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(mid.rotation.as_euler("xyz", degrees=True), [0.0, 0.0, 45.0], atol=1e-9)
    quarter = buf.lookup("world", "tool", 1_500)
    np.testing.assert_allclose(quarter.rotation.as_euler("xyz", degrees=True), [0.0, 0.0, 22.5], atol=1e-9)
    # the vectorised path agrees with single lookups
    rots, trans = buf.lookup_many("tool", "world", [1_000, 2_000, 3_000])
    for i, s in enumerate([1_000, 2_000, 3_000]):
        one = buf.lookup("tool", "world", s)
        np.testing.assert_allclose(trans[i], one.translation, atol=1e-12)
        assert (rots[i].inv() * one.rotation).magnitude() < 1e-12


def test_tf_out_of_order_records_and_short_way_interpolation() -> None:
    buf = TFBuffer()
    q1 = Rotation.from_euler("z", [[170.0]], degrees=True)[0]
    q2 = Rotation.from_euler("z", [[-170.0]], degrees=True)[0]
    buf.add(rec("w", "c", RigidTransform(q2, np.zeros(3)), 20))
    buf.add(rec("w", "c", RigidTransform(q1, np.zeros(3)), 10))
    mid = buf.lookup("w", "c", 15)
    assert abs(abs(mid.rotation.as_euler("xyz", degrees=True)[2]) - 180.0) < 1e-9


def test_tf_errors_name_both_frames() -> None:
    buf, _ = _hand_tree()
    buf.add(rec("odom", "other", RigidTransform(), static=True))
    with pytest.raises(TFError, match=r"'gripper'.*'other'|'other'.*'gripper'") as info:
        buf.lookup("other", "gripper", 0)
    assert "not connected" in str(info.value)
    with pytest.raises(TFError, match=r"unknown TF frame 'nowhere'.*'base'"):
        buf.lookup("base", "nowhere", 0)


def test_tf_error_outside_the_buffered_time_range() -> None:
    buf, _ = _hand_tree()
    with pytest.raises(TFError, match=r"base <- gripper at stamp 2000000000 ns.*base -> arm.*\[0, 1000000000\]"):
        buf.lookup("base", "gripper", 2_000_000_000)
    with pytest.raises(TFError, match="at stamp -1 ns"):
        buf.lookup("base", "gripper", -1)
    # static-only chains are valid at any time
    buf.lookup("camera", "base", 10**15)
    # within the tolerance the nearest sample is used
    tol = TFBuffer(tolerance_ns=10)
    tol.add(rec("a", "b", RigidTransform(Rotation.identity(), np.array([1.0, 0, 0])), 100))
    np.testing.assert_allclose(tol.lookup("a", "b", 105).translation, [1.0, 0.0, 0.0])
    with pytest.raises(TFError, match="tolerance 10 ns"):
        tol.lookup("a", "b", 111)


def test_tf_rejects_loops_and_two_parents() -> None:
    buf, _ = _hand_tree()
    with pytest.raises(CalibrationError, match="two"):
        buf.add(rec("camera", "gripper", RigidTransform(), static=True))
    with pytest.raises(CalibrationError, match="loop"):
        buf.add(rec("gripper", "base", RigidTransform(), static=True))


def test_tf_long_series_in_any_order_and_sign_gives_the_same_lookups() -> None:
    """A long dynamic series (past the buffers' growth steps), inserted in time order or shuffled and with random
    quaternion signs, interleaved with lookups (as the pipeline does), answers the same as the exact slerp."""
    rng = np.random.default_rng(4)
    n = 300
    stamps = np.arange(n, dtype=np.int64) * 10_000_000
    rotvecs = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    trans = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    Ts = [RigidTransform(Rotation.from_rotvec(r), t) for r, t in zip(rotvecs, trans, strict=True)]
    queries = stamps[:-1] + 3_000_000
    expected = []
    for k in range(n - 1):
        a = 0.3
        r0, r1 = Ts[k].rotation, Ts[k + 1].rotation
        r = r0 * Rotation.from_rotvec((r0.inv() * r1).as_rotvec() * a)
        expected.append((r, (1 - a) * Ts[k].translation + a * Ts[k + 1].translation))
    for order in (np.arange(n), rng.permutation(n)):
        tf = TFBuffer()
        for j, i in enumerate(order):
            q = Ts[i].quaternion_xyzw * (-1.0 if rng.random() < 0.5 else 1.0)
            tf.add(rec("base", "flange", RigidTransform(Rotation.from_quat(q), Ts[i].translation), int(stamps[i])))
            if j % 37 == 0 and j > 1:  # lookups between inserts must not leave a stale cache behind
                lo, hi = tf.time_range("base", "flange")
                tf.lookup("base", "flange", (lo + hi) // 2)
        assert tf.time_range("base", "flange") == (int(stamps[0]), int(stamps[-1]))
        for k in range(0, n - 1, 7):
            got = tf.lookup("base", "flange", int(queries[k]))
            r, t = expected[k]
            assert (got.rotation.inv() * r).magnitude() < 1e-9
            assert np.allclose(got.translation, t, atol=1e-12)


def test_tf_single_lookups_agree_with_the_vectorised_path_on_a_mixed_tree() -> None:
    """The quaternion fast path of ``lookup`` against ``lookup_many`` (scipy rotations): static and dynamic edges,
    chains up to a common ancestor from both sides, reversed lookups, stamps between samples and clamped within
    the tolerance."""
    rng = np.random.default_rng(11)
    buf = TFBuffer(tolerance_ns=5)
    buf.add(rec("world", "base", random_transform(rng), static=True))
    buf.add(rec("world", "camera", random_transform(rng), static=True))
    buf.add(rec("camera", "optical", random_transform(rng), static=True))
    for k in range(6):
        buf.add(rec("base", "flange", random_transform(rng), 100 * k))
        buf.add(rec("flange", "sensor", random_transform(rng), 100 * k + 30))
    buf.add(rec("sensor", "tool", random_transform(rng), static=True))
    stamps = [30, 31, 77, 130, 250, 499, 500, 503]
    pairs = [("optical", "tool"), ("tool", "optical"), ("base", "sensor"), ("world", "tool"), ("tool", "flange")]
    for target, source in pairs:
        rots, trans = buf.lookup_many(target, source, stamps)
        for i, st in enumerate(stamps):
            one = buf.lookup(target, source, st)
            np.testing.assert_allclose(one.translation, trans[i], atol=1e-12)
            assert (rots[i].inv() * one.rotation).magnitude() < 1e-12
    with pytest.raises(TFError, match="buffered only"):
        buf.lookup("world", "tool", 506)
