"""A TF buffer: static and dynamic transforms, slerp in time, chained and reversed lookups.

Records are duck-typed: anything with ``parent``, ``child``, ``translation`` (3,) metres, ``quaternion_xyzw``
(4,), ``header_stamp_ns`` (int) and ``static`` (bool), e.g. ``replay.sources.TransformStamped``. A record
``parent -> child`` holds ``T_parent_child`` (it maps child-frame coordinates into the parent frame),
as ROS TF.

``lookup(target, source, stamp_ns)`` returns ``T_target_source``: ``p_target = T.apply(p_source)``.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.transforms import RigidTransform, _quat_xyzw, _vec3


class TFError(CalibrationError):
    """A lookup failed: frames not connected, unknown frame, or a time outside the buffered range."""


class TransformRecordLike(Protocol):
    """What :meth:`TFBuffer.add` reads from a record."""

    @property
    def parent(self) -> str: ...
    @property
    def child(self) -> str: ...
    @property
    def translation(self) -> ArrayLike: ...
    @property
    def quaternion_xyzw(self) -> ArrayLike: ...
    @property
    def header_stamp_ns(self) -> int: ...
    @property
    def static(self) -> bool: ...


class _Edge:
    """One parent -> child edge: a constant transform (static) or a time series (dynamic).

    The series lives in numpy buffers that grow by doubling, so appending a sample (the usual case: TF arrives
    in time order) is O(1) and a lookup reads views, never rebuilding the whole series; quaternions are kept in
    the hemisphere of their predecessor as they arrive, so interpolation takes the short way.
    """

    def __init__(self, parent: str, child: str, static: RigidTransform | None = None) -> None:
        self.parent = parent
        self.child = child
        self.static = static
        self._static_q: NDArray[np.float64] | None = None
        self._n = 0
        self._ts = np.zeros(16, dtype=np.int64)
        self._tr = np.zeros((16, 3))
        self._q = np.zeros((16, 4))

    @property
    def stamps(self) -> NDArray[np.int64]:
        """Buffered stamps (n,) int64 ns, increasing (a view)."""
        return self._ts[: self._n]

    def _grow(self) -> None:
        cap = 2 * len(self._ts)
        for name in ("_ts", "_tr", "_q"):
            old = getattr(self, name)
            new = np.zeros((cap, *old.shape[1:]), dtype=old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)

    def insert(self, stamp_ns: int, t: NDArray[np.float64], q: NDArray[np.float64]) -> None:
        n = self._n
        q = np.asarray(q, dtype=np.float64)
        if n == 0 or stamp_ns > self._ts[n - 1]:
            if n == len(self._ts):
                self._grow()
            self._ts[n] = stamp_ns
            self._tr[n] = t
            self._q[n] = -q if n and float(np.dot(q, self._q[n - 1])) < 0 else q
            self._n = n + 1
            return
        i = int(np.searchsorted(self._ts[:n], stamp_ns, side="left"))
        if self._ts[i] == stamp_ns:  # same stamp again: the later record wins
            self._tr[i] = t
            self._q[i] = q
        else:  # out of order: shift the tail (rare)
            if n == len(self._ts):
                self._grow()
            self._ts[i + 1 : n + 1] = self._ts[i:n].copy()
            self._tr[i + 1 : n + 1] = self._tr[i:n].copy()
            self._q[i + 1 : n + 1] = self._q[i:n].copy()
            self._ts[i], self._tr[i], self._q[i] = stamp_ns, t, q
            self._n = n + 1
        # re-establish the hemisphere chain from the changed sample on
        qs = self._q[: self._n]
        for k in range(max(i, 1), self._n):
            if float(np.dot(qs[k], qs[k - 1])) < 0:
                qs[k] = -qs[k]

    def arrays(self) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        n = self._n
        return self._ts[:n], self._tr[:n], self._q[:n]

    def at_one(
        self, stamp_ns: int, tolerance_ns: int, *, target: str, source: str
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Quaternion (4,) xyzw and translation (3,) of ``T_parent_child`` at one stamp (see :meth:`at`)."""
        if self.static is not None:
            if self._static_q is None:
                self._static_q = np.asarray(self.static.rotation.as_quat(), dtype=np.float64)
            return self._static_q, np.asarray(self.static.translation, dtype=np.float64)
        n = self._n
        ts = self._ts
        lo, hi = int(ts[0]), int(ts[n - 1])
        if stamp_ns < lo - tolerance_ns or stamp_ns > hi + tolerance_ns:
            raise TFError(
                f"cannot look up {target} <- {source} at stamp {stamp_ns} ns: "
                f"transform {self.parent} -> {self.child} is buffered only for [{lo}, {hi}] ns "
                f"({n} samples; tolerance {tolerance_ns} ns)"
            )
        s = min(max(stamp_ns, lo), hi)
        if n == 1:
            return self._q[0], self._tr[0]
        j = min(max(int(np.searchsorted(ts[:n], s, side="right")), 1), n - 1)
        i = j - 1
        a = (s - int(ts[i])) / float(int(ts[j]) - int(ts[i]))
        return _q_slerp(self._q[i], self._q[j], a), self._tr[i] * (1.0 - a) + self._tr[j] * a

    def at(
        self, stamps_ns: NDArray[np.int64], tolerance_ns: int, *, target: str, source: str
    ) -> tuple[Rotation, NDArray[np.float64]]:
        """Rotations (N) and translations (N, 3) of ``T_parent_child`` at the stamps."""
        n = len(stamps_ns)
        if self.static is not None:
            return (
                Rotation.from_quat(np.tile(self.static.rotation.as_quat(), (n, 1))),
                np.tile(self.static.translation, (n, 1)),
            )
        ts, tr, q = self.arrays()
        lo, hi = int(ts[0]), int(ts[-1])
        bad = (stamps_ns < lo - tolerance_ns) | (stamps_ns > hi + tolerance_ns)
        if np.any(bad):
            bad_stamp = int(stamps_ns[np.flatnonzero(bad)[0]])
            raise TFError(
                f"cannot look up {target} <- {source} at stamp {bad_stamp} ns: "
                f"transform {self.parent} -> {self.child} is buffered only for [{lo}, {hi}] ns "
                f"({len(ts)} samples; tolerance {tolerance_ns} ns)"
            )
        s = np.clip(stamps_ns, lo, hi)
        if len(ts) == 1:
            return Rotation.from_quat(np.tile(q[0], (n, 1))), np.tile(tr[0], (n, 1))
        j = np.clip(np.searchsorted(ts, s, side="right"), 1, len(ts) - 1)
        i0 = j - 1
        dt = (ts[j] - ts[i0]).astype(np.float64)
        alpha = (s - ts[i0]).astype(np.float64) / dt
        r0 = Rotation.from_quat(q[i0])
        r1 = Rotation.from_quat(q[j])
        rel = (r0.inv() * r1).as_rotvec()
        rot = r0 * Rotation.from_rotvec(rel * alpha[:, None])
        trans = tr[i0] * (1.0 - alpha)[:, None] + tr[j] * alpha[:, None]
        return rot, trans


def _q_mul(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Hamilton product a ⊗ b of xyzw quaternions (the rotation b, then a)."""
    ax, ay, az, aw = a.tolist()  # Python floats: these run ~7 times per frame, where numpy's per-call cost dominates
    bx, by, bz, bw = b.tolist()
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def _q_conj(q: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([-q[0], -q[1], -q[2], q[3]])


def _q_rotate(q: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """v (3,) rotated by the unit xyzw quaternion q: v + 2w (u × v) + 2 u × (u × v), u = q's vector part."""
    ux, uy, uz, w = q.tolist()
    vx, vy, vz = v.tolist()
    tx, ty, tz = 2.0 * (uy * vz - uz * vy), 2.0 * (uz * vx - ux * vz), 2.0 * (ux * vy - uy * vx)
    return np.array([
        vx + w * tx + (uy * tz - uz * ty),
        vy + w * ty + (uz * tx - ux * tz),
        vz + w * tz + (ux * ty - uy * tx),
    ])


def _q_slerp(q0: NDArray[np.float64], q1: NDArray[np.float64], a: float) -> NDArray[np.float64]:
    """Geodesic interpolation from q0 (a = 0) to q1 (a = 1), unit xyzw quaternions in one hemisphere."""
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 1.0 - 1e-12:
        q = q0 + a * (q1 - q0)
        return np.asarray(q / np.linalg.norm(q), dtype=np.float64)
    theta = math.acos(min(d, 1.0))
    sin_t = math.sin(theta)
    q = (math.sin((1.0 - a) * theta) / sin_t) * q0 + (math.sin(a * theta) / sin_t) * q1
    return np.asarray(q / np.linalg.norm(q), dtype=np.float64)


class TFBuffer:
    """A buffer of TF edges forming a forest (each child has one parent).

    ``tolerance_ns``: a lookup up to this far outside an edge's buffered stamps is clamped to the nearest
    sample instead of failing (int nanoseconds, same clock as the records' ``header_stamp_ns``).
    """

    def __init__(self, *, tolerance_ns: int = 0) -> None:
        if tolerance_ns < 0:
            raise CalibrationError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        self.tolerance_ns = int(tolerance_ns)
        self._edges: dict[str, _Edge] = {}  # keyed by child frame
        self._frames: set[str] | None = None  # cache of every frame name

    # filling ----------------------------------------------------------------------------------------------
    def add(self, record: TransformRecordLike) -> None:
        """Add one TF record (static or dynamic); see the module docstring for the attributes read."""
        parent, child = str(record.parent).strip("/"), str(record.child).strip("/")
        if not parent or not child or parent == child:
            raise CalibrationError(f"TF record has bad frame names: parent {record.parent!r}, child {record.child!r}")
        t = _vec3(record.translation, name=f"TF {parent} -> {child} translation")
        q = _quat_xyzw(record.quaternion_xyzw, name=f"TF {parent} -> {child} quaternion_xyzw")
        self.add_transform(
            parent,
            child,
            RigidTransform(Rotation.from_quat(q), t),
            stamp_ns=int(record.header_stamp_ns),
            static=bool(record.static),
        )

    def add_transform(
        self, parent: str, child: str, transform: RigidTransform, *, stamp_ns: int = 0, static: bool = False
    ) -> None:
        """Add ``T_parent_child`` directly (e.g. a hand-eye result as a static transform)."""
        edge = self._edges.get(child)
        if edge is not None and edge.parent != parent:
            raise CalibrationError(
                f"TF frame {child!r} already has parent {edge.parent!r}; a transform from {parent!r} would give it two"
            )
        if edge is None:
            if self._is_ancestor(child, parent):
                raise CalibrationError(f"TF {parent} -> {child} would close a loop in the frame tree")
            edge = _Edge(parent, child)
            self._edges[child] = edge
            self._frames = None
        if static:
            edge.static = transform
        else:
            if edge.static is not None:
                raise CalibrationError(f"TF {parent} -> {child} is static; a dynamic transform for it is ambiguous")
            edge.insert(int(stamp_ns), transform.translation, transform.quaternion_xyzw)

    # queries ----------------------------------------------------------------------------------------------
    @property
    def frames(self) -> set[str]:
        """Every frame name seen (a new set)."""
        return set(self._known_frames())

    def _known_frames(self) -> set[str]:
        if self._frames is None:
            self._frames = set(self._edges)
            self._frames.update(e.parent for e in self._edges.values())
        return self._frames

    def parent_of(self, frame: str) -> str | None:
        """The parent of ``frame``, or None for a root."""
        e = self._edges.get(frame)
        return None if e is None else e.parent

    def root_of(self, frame: str) -> str:
        """The root of the tree that holds ``frame``."""
        self._require(frame)
        while (p := self.parent_of(frame)) is not None:
            frame = p
        return frame

    def time_range(self, parent: str, child: str) -> tuple[int, int] | None:
        """(first, last) buffered stamp of a dynamic edge in ns; None for a static edge."""
        e = self._edges.get(child)
        if e is None or e.parent != parent:
            raise TFError(f"no transform {parent} -> {child} in the buffer")
        if e.static is not None:
            return None
        return int(e.stamps[0]), int(e.stamps[-1])

    def time_bounds(self, target: str, source: str) -> tuple[int, int] | None:
        """The stamps (first, last) in ns at which ``lookup(target, source, .)`` succeeds without tolerance:
        the intersection of the buffered ranges of the dynamic edges on the path; None when every edge on it
        is static (valid at any time). Raises :class:`TFError` when the frames are not connected."""
        target, source = target.strip("/"), source.strip("/")
        self._require(target, other=source)
        self._require(source, other=target)
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise TFError(f"frames {target!r} and {source!r} are not connected (roots {up_t[-1]!r} and {up_s[-1]!r})")
        lo, hi = None, None
        for chain in (up_s, up_t):
            for frame in chain[: chain.index(common)]:
                e = self._edges[frame]
                if e.static is None:
                    first, last = int(e.stamps[0]), int(e.stamps[-1])
                    lo = first if lo is None else max(lo, first)
                    hi = last if hi is None else min(hi, last)
        if lo is None or hi is None:
            return None
        return lo, hi

    def can_transform(self, target: str, source: str, stamp_ns: int) -> bool:
        """Whether :meth:`lookup` would succeed."""
        try:
            self.lookup(target, source, stamp_ns)
        except TFError:
            return False
        return True

    def lookup(self, target: str, source: str, stamp_ns: int) -> RigidTransform:
        """``T_target_source`` at ``stamp_ns`` (int ns), slerp-interpolated between buffered samples.

        The single-stamp path works on quaternions in numpy (one scipy ``Rotation`` per call, against several
        per edge in :meth:`lookup_many`: 3–5× faster, and the pipeline makes ~7 lookups per frame); the two
        agree to 1e-12 (tested)."""
        target, source = target.strip("/"), source.strip("/")
        self._require(target, other=source)
        self._require(source, other=target)
        up_s, up_t = self._chain(source), self._chain(target)
        on_t = set(up_t)
        common = next((f for f in up_s if f in on_t), None)
        if common is None:
            raise TFError(f"frames {target!r} and {source!r} are not connected (roots {up_t[-1]!r} and {up_s[-1]!r})")
        stamp = int(stamp_ns)
        q_s, t_s = self._to_ancestor_one(up_s, common, stamp, target=target, source=source)  # T_common_source
        q_t, t_t = self._to_ancestor_one(up_t, common, stamp, target=target, source=source)  # T_common_target
        q_ti = _q_conj(q_t)
        q = _q_mul(q_ti, q_s)
        t = _q_rotate(q_ti, t_s - t_t)
        return RigidTransform(Rotation.from_quat(q), t)

    def _to_ancestor_one(
        self, chain: list[str], ancestor: str, stamp: int, *, target: str, source: str
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        q = np.array([0.0, 0.0, 0.0, 1.0])
        t = np.zeros(3)
        for frame in chain:
            if frame == ancestor:
                break
            q_e, t_e = self._edges[frame].at_one(stamp, self.tolerance_ns, target=target, source=source)
            t = _q_rotate(q_e, t) + t_e  # T_parent_source = T_parent_frame @ T_frame_source
            q = _q_mul(q_e, q)
        return q, t

    def lookup_many(self, target: str, source: str, stamps_ns: ArrayLike) -> tuple[Rotation, NDArray[np.float64]]:
        """Vectorised :meth:`lookup`: rotations (N stacked) and translations (N, 3) of ``T_target_source``."""
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        target, source = target.strip("/"), source.strip("/")
        self._require(target, other=source)
        self._require(source, other=target)
        n = len(stamps)
        up_s = self._chain(source)
        up_t = self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise TFError(f"frames {target!r} and {source!r} are not connected (roots {up_t[-1]!r} and {up_s[-1]!r})")
        rot_s, tr_s = self._to_ancestor(up_s, common, stamps, target=target, source=source)  # T_common_source
        rot_t, tr_t = self._to_ancestor(up_t, common, stamps, target=target, source=source)  # T_common_target
        inv = rot_t.inv()
        rot = inv * rot_s
        trans = inv.apply(tr_s - tr_t)
        return rot, np.asarray(trans, dtype=np.float64).reshape(n, 3)

    # internals --------------------------------------------------------------------------------------------
    def _require(self, frame: str, *, other: str | None = None) -> None:
        if frame not in self._known_frames():
            known = ", ".join(sorted(self._known_frames())) or "none"
            extra = f" (looking up {frame!r} <-> {other!r})" if other is not None else ""
            raise TFError(f"unknown TF frame {frame!r}{extra}; known frames: {known}")

    def _chain(self, frame: str) -> list[str]:
        out = [frame]
        while (p := self.parent_of(out[-1])) is not None:
            out.append(p)
        return out

    def _is_ancestor(self, maybe_ancestor: str, frame: str) -> bool:
        return maybe_ancestor in self._chain(frame) if frame in self._known_frames() else maybe_ancestor == frame

    def _to_ancestor(
        self, chain: list[str], ancestor: str, stamps: NDArray[np.int64], *, target: str, source: str
    ) -> tuple[Rotation, NDArray[np.float64]]:
        n = len(stamps)
        rot = Rotation.from_quat(np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))
        trans = np.zeros((n, 3))
        for frame in chain:
            if frame == ancestor:
                break
            edge = self._edges[frame]
            r_e, t_e = edge.at(stamps, self.tolerance_ns, target=target, source=source)
            # T_parent_source = T_parent_frame @ T_frame_source
            trans = r_e.apply(trans) + t_e
            rot = r_e * rot
        return rot, trans
