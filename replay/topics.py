"""Which topics replay uses: discovery by message type, overrides by option or config file.

Discovery rules (each choice comes with a one-line reason that ``inspect`` prints):

- depth: the ``sensor_msgs/Image`` topic, or an image_transport ``…/compressedDepth`` topic
  (``sensor_msgs/CompressedImage``) when its raw image was not recorded beside it, or a ``…/compressed`` one
  whose name contains ``depth`` (a driver's 16-bit PNG depth; colour ``…/compressed`` topics are not depth) when
  its raw image was not recorded beside it; among several, the only one whose name contains ``depth``.
- camera_info: the ``sensor_msgs/CameraInfo`` topic; among several, the one in the depth image's namespace
  (``/camera/depth`` for ``/camera/depth/image_rect_raw`` and ``/camera/depth/image_rect_raw/compressedDepth``).
- wrench: the ``geometry_msgs/WrenchStamped`` topic (else a header-less ``geometry_msgs/Wrench`` one).
- tf: every ``tf2_msgs/TFMessage`` / legacy ``tf/tfMessage`` topic, ``/tf_static`` first.

Topics under ``/virdo_est/`` (estimates an earlier replay added) are never discovered, only overridden.

Several candidates that the rules cannot separate are a :class:`TopicError` listing them and naming the
override. Overrides come from options or from the ``[topics]`` table of a TOML config file::

    [topics]
    depth = "/camera/depth/image_rect_raw"
    camera_info = "/camera/depth/camera_info"
    wrench = "/ft/wrench"
    tf = ["/tf", "/tf_static"]
"""

from __future__ import annotations

import os
import tomllib
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Any

from replay.errors import TopicError
from replay.sources.base import LogSource, TopicInfo
from replay.sources.decode import CAMERA_INFO_TYPES, DEPTH_TYPES, IMAGE, TF_TYPES, WRENCH_STAMPED, WRENCH_TYPES

ROLES = ("depth", "camera_info", "wrench", "tf")
ESTIMATE_PREFIX = "/virdo_est/"
_COMPRESSED_DEPTH = "/compressedDepth"
_COMPRESSED = "/compressed"


def _image_base(topic: str) -> str:
    """The raw image topic of an image_transport sub-topic (``…/image_rect_raw/compressedDepth`` or
    ``…/image_rect_raw/compressed`` -> ``…/image_rect_raw``); any other topic as it is."""
    return topic.removesuffix(_COMPRESSED_DEPTH).removesuffix(_COMPRESSED)


def _compressed_depth_candidate(topic: str) -> bool:
    """An image_transport topic that can hold depth: ``…/compressedDepth``, or ``…/compressed`` named *depth*."""
    return topic.endswith(_COMPRESSED_DEPTH) or (topic.endswith(_COMPRESSED) and "depth" in topic.lower())


_ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "depth": DEPTH_TYPES,
    "camera_info": CAMERA_INFO_TYPES,
    "wrench": WRENCH_TYPES,
    "tf": TF_TYPES,
}
_OPTION = {
    "depth": "--depth-topic",
    "camera_info": "--camera-info-topic",
    "wrench": "--wrench-topic",
    "tf": "--tf-topic",
}


class TopicOverrideError(TopicError):
    """An override names a topic the log lacks, or one of the wrong type (a user error, never reported away)."""


@dataclass(frozen=True)
class TopicOverrides:
    """Topics chosen by the user; None = discover. ``tf`` is a tuple of topic names."""

    depth: str | None = None
    """Depth image topic (``sensor_msgs/Image``, 16UC1 mm or 32FC1 m)."""
    camera_info: str | None = None
    """Intrinsics topic (``sensor_msgs/CameraInfo``)."""
    wrench: str | None = None
    """Force/torque topic (``geometry_msgs/WrenchStamped`` or ``Wrench``)."""
    tf: tuple[str, ...] | None = None
    """TF topics (``tf2_msgs/TFMessage`` or ``tf/tfMessage``)."""

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, origin: str) -> TopicOverrides:
        """From a ``[topics]`` table; ``origin`` (a file name) is named in errors."""
        values: dict[str, Any] = {}
        for key, value in data.items():
            if key not in ROLES:
                raise TopicError(f"{origin}: [topics] has unknown key {key!r} (expected one of {', '.join(ROLES)})")
            if key == "tf":
                items = [value] if isinstance(value, str) else value
                if not isinstance(items, list) or not all(isinstance(v, str) and v for v in items):
                    raise TopicError(f"{origin}: [topics] tf must be a topic name or a list of topic names")
                values[key] = tuple(items)
            else:
                if not isinstance(value, str) or not value:
                    raise TopicError(f"{origin}: [topics] {key} must be a topic name (a non-empty string)")
                values[key] = value
        return cls(**values)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> TopicOverrides:
        """The ``[topics]`` table of a TOML file (absent table: no overrides)."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError as exc:
            raise TopicError(f"{p}: no such config file") from exc
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise TopicError(f"{p}: not valid TOML: {exc}") from exc
        table = data.get("topics", {})
        if not isinstance(table, dict):
            raise TopicError(f"{p}: [topics] must be a table")
        return cls.from_mapping(table, origin=str(p))

    def merged(self, other: TopicOverrides) -> TopicOverrides:
        """These overrides with ``other``'s non-None values on top (options over config file)."""
        return replace(self, **{k: getattr(other, k) for k in ROLES if getattr(other, k) is not None})


@dataclass(frozen=True)
class TopicSelection:
    """The topics replay uses, with why each was chosen.

    ``camera_info`` and ``wrench`` may be None (then intrinsics must come from a calibration file, and frames
    carry no wrench); ``reasons`` maps each role to a one-line reason; ``warnings`` lists what is missing.
    """

    depth: str
    camera_info: str | None
    wrench: str | None
    tf: tuple[str, ...]
    reasons: dict[str, str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def topics(self) -> list[str]:
        """Every selected topic name, once."""
        names = [self.depth, self.camera_info, self.wrench, *self.tf]
        return list(dict.fromkeys(n for n in names if n))

    def as_dict(self) -> dict[str, Any]:
        """``{depth, camera_info, wrench, tf}`` (JSON-ready; tf a list)."""
        return {
            "depth": self.depth,
            "camera_info": self.camera_info,
            "wrench": self.wrench,
            "tf": list(self.tf),
        }


def _check_override(role: str, name: str, by_name: dict[str, TopicInfo], where: str) -> str:
    if name not in by_name:
        known = ", ".join(sorted(by_name)) or "none"
        raise TopicOverrideError(
            f"{where}: {role} topic {name!r} (given by override) is not in the log (topics: {known})"
        )
    if by_name[name].type not in _ROLE_TYPES[role]:
        raise TopicOverrideError(
            f"{where}: {role} topic {name} has type {by_name[name].type}, expected {' or '.join(_ROLE_TYPES[role])}"
        )
    return name


def _ambiguous(role: str, names: Sequence[str], where: str) -> TopicError:
    return TopicError(
        f"{where}: several {role} topics ({', '.join(sorted(names))}): choose one with {_OPTION[role]} "
        f"or '{role} = \"...\"' in the [topics] table of the config file"
    )


def discover(
    topics: Sequence[TopicInfo],
    overrides: TopicOverrides | None = None,
    *,
    where: str = "log",
    require_wrench: bool = False,
    warn: bool = True,
) -> TopicSelection:
    """Choose the depth, camera-info, wrench and TF topics of a log (see the module docstring for the rules).

    ``where`` (the log path) is named in errors. A missing depth topic is a :class:`TopicError`; a missing
    wrench topic too when ``require_wrench``, else a warning (``warnings.warn`` unless ``warn`` is False, and
    always in ``TopicSelection.warnings``).
    """
    ov = overrides or TopicOverrides()
    by_name = {t.name: t for t in topics}
    reasons: dict[str, str] = {}
    notes: list[str] = []

    def of(role: str) -> list[TopicInfo]:
        found = [t for t in topics if t.type in _ROLE_TYPES[role] and not t.name.startswith(ESTIMATE_PREFIX)]
        if role != "depth":
            return found
        raw = {t.name for t in found if t.type == IMAGE}
        # compressed images: image_transport's compressedDepth ones and depth-named compressed ones, not beside
        # their raw image (nor a compressed one beside a compressedDepth one of the same image)
        comp = [t for t in found if t.type != IMAGE and _compressed_depth_candidate(t.name)
                and _image_base(t.name) not in raw]
        cd_bases = {_image_base(t.name) for t in comp if t.name.endswith(_COMPRESSED_DEPTH)}
        comp = [t for t in comp if t.name.endswith(_COMPRESSED_DEPTH) or _image_base(t.name) not in cd_bases]
        return [t for t in found if t.type == IMAGE] + comp

    # depth
    if ov.depth is not None:
        depth = _check_override("depth", ov.depth, by_name, where)
        reasons["depth"] = "given by override"
    else:
        cands = of("depth")
        if not cands:
            raise TopicError(
                f"{where}: no depth topic (no sensor_msgs/Image, …/compressedDepth or depth …/compressed topic; "
                f"the log has {len(topics)} topics)"
            )
        if len(cands) == 1:
            kind = ("sensor_msgs/Image" if cands[0].type == IMAGE else "compressedDepth image"
                    if cands[0].name.endswith(_COMPRESSED_DEPTH) else "compressed (PNG) depth image")
            depth, reasons["depth"] = cands[0].name, f"the only {kind} topic"
        else:
            named = [t for t in cands if "depth" in t.name.lower()]
            if len(named) != 1:
                raise _ambiguous("depth", [t.name for t in (named or cands)], where)
            depth = named[0].name
            reasons["depth"] = f"the only Image topic named *depth* (of {len(cands)} Image topics)"
    if by_name[depth].count == 0:
        notes.append(f"depth topic {depth} has no messages")

    # camera info
    camera_info: str | None
    if ov.camera_info is not None:
        camera_info = _check_override("camera_info", ov.camera_info, by_name, where)
        reasons["camera_info"] = "given by override"
    else:
        cands = of("camera_info")
        ns = str(PurePosixPath(_image_base(depth)).parent)
        if not cands:
            camera_info = None
            reasons["camera_info"] = "none in the log: intrinsics must come from the calibration file"
            notes.append(f"{where}: no sensor_msgs/CameraInfo topic")
        elif len(cands) == 1:
            camera_info, reasons["camera_info"] = cands[0].name, "the only sensor_msgs/CameraInfo topic"
        else:
            same = [t for t in cands if str(PurePosixPath(t.name).parent) == ns]
            if len(same) != 1:
                raise _ambiguous("camera_info", [t.name for t in (same or cands)], where)
            camera_info = same[0].name
            reasons["camera_info"] = f"the CameraInfo topic in the depth topic's namespace {ns}"

    # wrench
    wrench: str | None
    if ov.wrench is not None:
        wrench = _check_override("wrench", ov.wrench, by_name, where)
        reasons["wrench"] = "given by override"
    else:
        cands = of("wrench")
        stamped = [t for t in cands if t.type == WRENCH_STAMPED]
        pool = stamped or cands
        if not pool:
            if require_wrench:
                raise TopicError(f"{where}: no wrench topic (no geometry_msgs/WrenchStamped or Wrench topic)")
            wrench = None
            reasons["wrench"] = "none in the log: frames carry no force"
            notes.append(f"{where}: no wrench topic; frames carry no force")
        elif len(pool) == 1:
            wrench = pool[0].name
            reasons["wrench"] = f"the only {pool[0].type} topic"
        else:
            raise _ambiguous("wrench", [t.name for t in pool], where)

    # tf
    if ov.tf is not None:
        tf = tuple(_check_override("tf", n, by_name, where) for n in ov.tf)
        reasons["tf"] = "given by override"
    else:
        found = sorted((t.name for t in of("tf")), key=lambda n: (not n.endswith("tf_static"), n))
        tf = tuple(found)
        reasons["tf"] = "every TF topic" if tf else "none in the log"

    if warn:
        for note in notes:
            warnings.warn(note, stacklevel=2)
    return TopicSelection(
        depth=depth, camera_info=camera_info, wrench=wrench, tf=tf, reasons=reasons, warnings=tuple(notes)
    )


def select_topics(
    source: LogSource,
    overrides: TopicOverrides | None = None,
    *,
    require_wrench: bool = False,
    warn: bool = True,
) -> TopicSelection:
    """:func:`discover` over an open log's topics."""
    return discover(source.topics, overrides, where=str(source.path), require_wrench=require_wrench, warn=warn)
