"""Fuzz campaign of the log readers: mutated copies of small logs in every supported format, each read whole.

Sources (written here, a few kB to ~150 kB each, small chunks so there are many chunk boundaries): a ROS 2 MCAP
(mcap-ros2-support's writer), a ros1-profile MCAP (``mcap`` writer, ``ros1msg`` schemas, ROS 1 bytes), ROS 1
bags uncompressed / lz4 / bz2 (rosbags), rosbag2 folders with sqlite3 and MCAP storage (rosbags), and a ROS 2
MCAP whose depth is image_transport's compressedDepth (PNG). Each holds depth, CameraInfo, WrenchStamped, TF
and a PointCloud2.

Mutation kinds: ``truncate_boundary`` (every top-level record / chunk boundary of the file, every sqlite page
boundary), ``truncate_random``, ``bitflip`` (1–8 bits), ``zero_range``, ``dup_range`` (a range repeated in
place), ``crc`` (an MCAP chunk, data-end, summary or attachment CRC; MCAP formats only), ``header`` (the file
header: MCAP header record, bag version line and bag header record, sqlite's 100-byte header),
``summary_index`` (MCAP summary section and footer, bag index records and connection / chunk-info records,
sqlite's schema page, a rosbag2 folder's metadata.yaml). Folder formats mutate their storage file, or
metadata.yaml where said.

Each case is read whole in a forked worker process (``inspect_log``: every raw message and topic discovery;
then every record of every decodable topic through ``LogSource.messages``, and again with the ``mcap`` backend
for ``.mcap`` files), under a wall-clock bound enforced by the parent (the worker is killed past it) and an
address-space limit (``RLIMIT_AS``) so that a trusted garbage length fails as an allocation rather than
swapping the machine. Outcomes: ``read`` (read whole), ``refused`` (a :class:`replay.errors.ReplayError`, one
line, naming the file), ``bad_error`` (a ReplayError of several lines or not naming the file), ``exception``
(any other exception: a bug), ``hang`` (past the bound), ``crash`` (the worker died), ``modified`` (the input's
hash changed). Prints a table by format and by kind, and the machine. A damaged case that reads whole is damage
the format cannot see: bag and sqlite3 payloads carry no checksum, and MCAP's data-section, summary and
attachment CRCs are not checked by either library when it seeks over intact chunks (chunk CRCs are). Usage::

    PYTHONPATH=. .venv/bin/python benchmarks/fuzz_logs.py [--cases 10000] [--seed 0] [--timeout 20] [--json F] \
        [--formats rosbag2_sqlite3,...]

The test ``tests/replay/test_fuzz.py`` runs a seeded slice of the same campaign.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import multiprocessing as mp
import os
import random
import resource
import shutil
import struct
import sys
import tempfile
import time
import traceback
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMATS = (
    "mcap_ros2",
    "mcap_ros1",
    "bag",
    "bag_lz4",
    "bag_bz2",
    "rosbag2_sqlite3",
    "rosbag2_mcap",
    "compressed_depth",
)
KINDS = (
    "truncate_boundary",
    "truncate_random",
    "bitflip",
    "zero_range",
    "dup_range",
    "crc",
    "header",
    "summary_index",
)
OUTCOMES = ("read", "refused", "bad_error", "exception", "hang", "crash", "modified")
GOOD = ("read", "refused")

T0 = 1_700_000_000_000_000_000
FRAME_DT = 33_333_333
MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_MAGIC = b"#ROSBAG V2.0\n"


# ------------------------------------------------------------------------------------------------ sources
def _session_messages(frames: int, *, compressed_depth: bool) -> list[tuple[str, str, int, dict[str, Any]]]:
    """(topic, type, log_time_ns, ROS 2 field dict) of a tiny session, in log-time order."""
    from replay.sinks.rosmsg import header_dict

    rng = np.random.default_rng(7)
    h, w = 12, 16
    K = [20.0, 0.0, 7.5, 0.0, 20.0, 5.5, 0.0, 0.0, 1.0]
    ident = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    out: list[tuple[str, str, int, dict[str, Any]]] = [
        ("/tf_static", "tf2_msgs/msg/TFMessage", T0, {"transforms": [{
            "header": header_dict(T0, "world"), "child_frame_id": "base",
            "transform": {"translation": {"x": 0.0, "y": 0.0, "z": 0.5}, "rotation": ident}}]}),
    ]
    for i in range(frames):
        t = T0 + 10_000_000 + i * FRAME_DT
        stamp = t - 4_000_000
        mm = rng.integers(300, 1500, size=(h, w)).astype(np.uint16)
        hdr = header_dict(stamp, "camera_depth_optical_frame")
        if compressed_depth:
            import cv2

            ok, png = cv2.imencode(".png", mm)
            assert ok
            data = struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()
            out.append(("/camera/depth/image_rect_raw/compressedDepth", "sensor_msgs/msg/CompressedImage", t,
                        {"header": hdr, "format": "16UC1; compressedDepth png", "data": data}))
        else:
            out.append(("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", t, {
                "header": hdr, "height": h, "width": w, "encoding": "16UC1", "is_bigendian": False,
                "step": 2 * w, "data": mm.astype("<u2").tobytes()}))
        out.append(("/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo", t + 2, {
            "header": hdr, "height": h, "width": w, "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": K,
            "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [*K[:3], 0.0, *K[3:6], 0.0, *K[6:], 0.0],
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}))
        pts = rng.normal(size=(3, 3)).astype("<f4")
        out.append(("/camera/depth/points", "sensor_msgs/msg/PointCloud2", t + 3, {
            "header": hdr, "height": 1, "width": 3,
            "fields": [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate("xyz")],
            "is_bigendian": False, "point_step": 12, "row_step": 36, "data": pts.tobytes(), "is_dense": True}))
        out.append(("/tf", "tf2_msgs/msg/TFMessage", t + 4, {"transforms": [{
            "header": header_dict(stamp, "base"), "child_frame_id": "camera_depth_optical_frame",
            "transform": {"translation": {"x": 0.1 * i, "y": 0.0, "z": 0.0}, "rotation": ident}}]}))
    for j in range((frames + 1) * 8):
        t = T0 + j * (FRAME_DT // 8)
        out.append(("/ft/wrench", "geometry_msgs/msg/WrenchStamped", t, {
            "header": header_dict(t - 1_000_000, "ft_sensor"),
            "wrench": {"force": {"x": 1.0 + j, "y": -0.5, "z": 2.0}, "torque": {"x": 0.1, "y": 0.0, "z": -0.1}}}))
    out.sort(key=lambda m: m[2])
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def write_source(fmt: str, root: Path, *, frames: int = 6) -> Path:
    """Write the tiny session of ``fmt`` (one of :data:`FORMATS`) under ``root``; return the log's path."""
    from replay.sinks.rosmsg import serialize, typestore

    root.mkdir(parents=True, exist_ok=True)
    msgs = _session_messages(frames, compressed_depth=fmt == "compressed_depth")
    types = sorted({m[1] for m in msgs})
    if fmt in ("mcap_ros2", "compressed_depth"):
        from mcap_ros2.writer import Writer as Ros2Writer

        path = root / f"{fmt}.mcap"
        ts = typestore(2)
        with path.open("wb") as f:
            w = Ros2Writer(f, chunk_size=2048)
            sids = {t: w.register_msgdef(t, ts.generate_msgdef(t, ros_version=2)[0]) for t in types}
            for topic, typ, t_ns, data in msgs:
                w.write_message(topic, sids[typ], _plain(data), log_time=t_ns, publish_time=t_ns)
            w.finish()
        return path
    if fmt == "mcap_ros1":
        from mcap.writer import CompressionType, Writer

        path = root / f"{fmt}.mcap"
        ts = typestore(1)
        with path.open("wb") as f:
            w = Writer(f, chunk_size=2048, compression=CompressionType.LZ4)
            w.start(profile="ros1", library="fuzz_logs")
            cids: dict[str, int] = {}
            for topic, typ, _t, _d in msgs:
                if topic not in cids:
                    ros1_name = typ.replace("/msg/", "/")
                    sid = w.register_schema(ros1_name, "ros1msg", ts.generate_msgdef(typ, ros_version=1)[0].encode())
                    cids[topic] = w.register_channel(topic, "ros1", sid)
            w.add_attachment(create_time=T0, log_time=T0, name="calib.yaml", media_type="text/yaml", data=b"a: 1\n")
            for seq, (topic, typ, t_ns, data) in enumerate(msgs):
                w.add_message(cids[topic], t_ns, serialize(ts, typ, data, ros_version=1), t_ns, seq)
            w.finish()
        return path
    if fmt.startswith("bag"):
        from rosbags.rosbag1 import Writer as Writer1

        path = root / f"{fmt}.bag"
        ts = typestore(1)
        w1 = Writer1(path)
        w1.chunk_threshold = 2048
        if fmt != "bag":
            w1.set_compression(Writer1.CompressionFormat[fmt.removeprefix("bag_").upper()])
        with w1:
            conns: dict[str, Any] = {}
            for topic, typ, t_ns, data in msgs:
                if topic not in conns:
                    conns[topic] = w1.add_connection(topic, typ, typestore=ts)
                w1.write(conns[topic], t_ns, serialize(ts, typ, data, ros_version=1))
        return path
    if fmt.startswith("rosbag2_"):
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        path = root / fmt
        ts = typestore(2)
        plugin = StoragePlugin.MCAP if fmt == "rosbag2_mcap" else StoragePlugin.SQLITE3
        with Writer2(path, version=9, storage_plugin=plugin) as w2:
            conns2: dict[str, Any] = {}
            for topic, typ, t_ns, data in msgs:
                if topic not in conns2:
                    conns2[topic] = w2.add_connection(topic, typ, typestore=ts)
                w2.write(conns2[topic], t_ns, serialize(ts, typ, data, ros_version=2))
        return path
    raise ValueError(f"unknown format {fmt!r} (expected one of {', '.join(FORMATS)})")


# ------------------------------------------------------------------------------------------ file structure
@dataclass
class Layout:
    """Where things are in one (storage) file: offsets of record starts, CRC fields, header and index ranges."""

    size: int
    boundaries: list[int] = field(default_factory=list)
    crcs: list[int] = field(default_factory=list)
    header: tuple[int, int] = (0, 0)
    index: list[tuple[int, int]] = field(default_factory=list)


def mcap_layout(data: bytes) -> Layout:
    """Top-level records of an MCAP file (opcode, u64 length, body) from its leading magic."""
    lay = Layout(size=len(data), boundaries=[len(MCAP_MAGIC)])
    pos = len(MCAP_MAGIC)
    summary_start = None
    while pos + 9 <= len(data):
        op = data[pos]
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        body = pos + 9
        end = body + n
        if end > len(data):
            break
        if op == 0x01:
            lay.header = (0, end)
        elif op == 0x06:  # chunk: start, end, uncompressed size, CRC
            lay.crcs.append(body + 24)
        elif op == 0x0F:  # data end: data section CRC
            lay.crcs.append(body)
        elif op == 0x09 and n >= 4:  # attachment: CRC last
            lay.crcs.append(end - 4)
        elif op == 0x02:  # footer: summary start, summary offset start, summary CRC
            lay.crcs.append(body + 16)
            (s,) = struct.unpack_from("<Q", data, body)
            summary_start = s or pos
            lay.index.append((summary_start, len(data)))
        pos = end
        lay.boundaries.append(pos)
    if summary_start is None:
        lay.index.append((max(0, len(data) - 256), len(data)))
    return lay


def bag_layout(data: bytes) -> Layout:
    """Records of a ROS 1 bag (u32 header length, header fields, u32 data length, data)."""
    lay = Layout(size=len(data), boundaries=[len(BAG_MAGIC)])
    pos = len(BAG_MAGIC)
    while pos + 8 <= len(data):
        (hn,) = struct.unpack_from("<I", data, pos)
        hdr = data[pos + 4 : pos + 4 + hn]
        if pos + 4 + hn + 4 > len(data):
            break
        (dn,) = struct.unpack_from("<I", data, pos + 4 + hn)
        end = pos + 8 + hn + dn
        if end > len(data):
            break
        fields: dict[bytes, bytes] = {}
        i = 0
        while i + 4 <= len(hdr):
            (fn,) = struct.unpack_from("<I", hdr, i)
            name, _, value = hdr[i + 4 : i + 4 + fn].partition(b"=")
            fields[name] = value
            i += 4 + fn
        op = fields.get(b"op", b"\x00")[:1]
        if op == b"\x03":  # bag header
            lay.header = (0, end)
        elif op in (b"\x04", b"\x06", b"\x07"):  # index data, chunk info, connection
            lay.index.append((pos, end))
        pos = end
        lay.boundaries.append(pos)
    return lay


def sqlite_layout(data: bytes) -> Layout:
    """Pages of an sqlite3 file (page size from its header)."""
    page = struct.unpack_from(">H", data, 16)[0] if len(data) >= 18 else 4096
    page = 65536 if page == 1 else page or 4096
    lay = Layout(size=len(data), boundaries=list(range(page, len(data), page)), header=(0, min(100, len(data))))
    lay.index.append((0, min(page, len(data))))  # page 1: the schema table's b-tree
    return lay


def storage_file(log: Path) -> Path:
    """The file a mutation changes: the log itself, or a rosbag2 folder's storage file."""
    if log.is_dir():
        return next(p for p in sorted(log.iterdir()) if p.suffix in (".mcap", ".db3"))
    return log


def layout_of(path: Path) -> Layout:
    data = path.read_bytes()
    if data.startswith(MCAP_MAGIC):
        return mcap_layout(data)
    if data.startswith(BAG_MAGIC):
        return bag_layout(data)
    return sqlite_layout(data)


# -------------------------------------------------------------------------------------------------- cases
@dataclass(frozen=True)
class Case:
    """One mutation of one source: ``target`` "storage" or "metadata"; ``ops`` the edits in order."""

    id: int
    fmt: str
    kind: str
    target: str
    ops: tuple[tuple[Any, ...], ...]


def _rand_range(rng: random.Random, lo: int, hi: int, max_len: int) -> tuple[int, int]:
    a = rng.randrange(lo, max(lo + 1, hi))
    return a, min(hi, a + rng.randint(1, max_len))


def make_cases(sources: dict[str, Path], n_cases: int, seed: int) -> list[Case]:
    """About ``n_cases`` cases over ``sources`` (format -> log path), split evenly by format; within a format
    every truncation boundary once (when the share allows), the rest spread over the other kinds."""
    rng = random.Random(seed)
    cases: list[Case] = []
    per_fmt = max(1, n_cases // len(sources))
    for fmt, log in sources.items():
        store = storage_file(log)
        lay = layout_of(store)
        size = lay.size
        mine: list[tuple[str, str, tuple[tuple[Any, ...], ...]]] = []
        bounds = sorted(set(lay.boundaries) - {size})
        if len(bounds) > per_fmt // 4:
            bounds = sorted(rng.sample(bounds, per_fmt // 4))
        mine += [("truncate_boundary", "storage", (("truncate", b),)) for b in bounds]
        kinds = [k for k in KINDS if k != "truncate_boundary" and (k != "crc" or lay.crcs)]
        rest = per_fmt - len(mine)
        for i in range(rest):
            kind = kinds[i % len(kinds)]
            target = "storage"
            ops: tuple[tuple[Any, ...], ...]
            if kind == "truncate_random":
                ops = (("truncate", rng.randrange(0, size)),)
            elif kind == "bitflip":
                ops = tuple(("flip", rng.randrange(size), rng.randrange(8)) for _ in range(rng.randint(1, 8)))
            elif kind == "zero_range":
                ops = (("zero", *_rand_range(rng, 0, size, rng.choice((4, 64, 1024)))),)
            elif kind == "dup_range":
                ops = (("dup", *_rand_range(rng, 0, size, rng.choice((8, 128, 2048)))),)
            elif kind == "crc":
                ops = (("xor32", rng.choice(lay.crcs), rng.randrange(1, 1 << 32)),)
            elif kind == "header":
                a, b = lay.header if lay.header[1] > lay.header[0] else (0, min(64, size))
                ops = _damage(rng, a, b)
            elif log.is_dir() and rng.random() < 0.5:  # summary_index: a rosbag2 folder's metadata.yaml
                target = "metadata"
                ops = _damage(rng, 0, (log / "metadata.yaml").stat().st_size)
            else:  # summary_index: the storage file's summary or index records
                a, b = rng.choice(lay.index) if lay.index else (0, size)
                ops = _damage(rng, a, b)
            mine.append((kind, target, ops))
        for kind, target, ops in mine:
            cases.append(Case(len(cases), fmt, kind, target, ops))
    return cases


def _damage(rng: random.Random, a: int, b: int) -> tuple[tuple[Any, ...], ...]:
    """A damage inside [a, b): flipped bits, a zeroed range, a duplicated range or a truncation there."""
    b = max(b, a + 1)
    how = rng.randrange(4)
    if how == 0:
        return tuple(("flip", rng.randrange(a, b), rng.randrange(8)) for _ in range(rng.randint(1, 4)))
    if how == 1:
        return (("zero", *_rand_range(rng, a, b, 16)),)
    if how == 2:
        return (("dup", *_rand_range(rng, a, b, 32)),)
    return (("truncate", rng.randrange(a, b)),)


def apply_ops(data: bytes, ops: tuple[tuple[Any, ...], ...]) -> bytes:
    buf = bytearray(data)
    for op in ops:
        if op[0] == "truncate":
            del buf[op[1] :]
        elif op[0] == "flip" and op[1] < len(buf):
            buf[op[1]] ^= 1 << op[2]
        elif op[0] == "zero":
            buf[op[1] : op[2]] = bytes(len(buf[op[1] : op[2]]))
        elif op[0] == "dup":
            buf[op[2] : op[2]] = buf[op[1] : op[2]]
        elif op[0] == "xor32" and op[1] + 4 <= len(buf):
            (v,) = struct.unpack_from("<I", buf, op[1])
            struct.pack_into("<I", buf, op[1], v ^ op[2])
    return bytes(buf)


def materialise(case: Case, source: Path, dst_root: Path) -> Path:
    """A mutated copy of ``source`` under ``dst_root`` (the source itself is only read)."""
    dst = dst_root / source.name
    if source.is_dir():
        shutil.copytree(source, dst)
        target = dst / "metadata.yaml" if case.target == "metadata" else storage_file(dst)
    else:
        shutil.copyfile(source, dst)
        target = dst
    target.write_bytes(apply_ops(target.read_bytes(), case.ops))
    return dst


def digest(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


# -------------------------------------------------------------------------------------------------- reading
def read_whole(path: Path) -> int:
    """Read a log as replay and inspect do: every raw message, topic discovery, every record of every topic
    replay decodes (and again with the mcap backend for an .mcap file). Returns the records read."""
    from replay.sources import SUPPORTED_TYPES, open_log
    from replay.sources.summary import inspect_log

    inspect_log(path)
    n = 0
    backends = ["auto", "mcap"] if path.is_file() and path.suffix == ".mcap" else ["auto"]
    for backend in backends:
        with open_log(path, backend=backend) as log:
            names = [t.name for t in log.topics if t.type in SUPPORTED_TYPES]
            _ = (log.start_ns, log.end_ns)
            for _rec in log.messages(names):
                n += 1
    return n


def classify(path: Path) -> tuple[str, str]:
    """(outcome, detail) of reading ``path`` whole in this process."""
    from replay.errors import ReplayError

    try:
        read_whole(path)
    except ReplayError as exc:
        text = str(exc)
        if "\n" in text or str(path) not in text:
            return "bad_error", f"{type(exc).__name__}: {text[:300]}"
        return "refused", text.removeprefix(f"{path}: ")[:200]
    except BaseException as exc:  # what the fuzzing is for: anything else is a bug
        tb = traceback.extract_tb(exc.__traceback__)
        where = f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?"
        return "exception", f"{type(exc).__name__} at {where}: {str(exc)[:200]}"
    return "read", ""


def _worker(conn: Any, mem_limit: int) -> None:
    if mem_limit > 0:
        resource.setrlimit(resource.RLIMIT_AS, (mem_limit, mem_limit))
    while True:
        job = conn.recv()
        if job is None:
            return
        conn.send(classify(Path(job)))


class Runner:
    """A forked worker that reads cases one by one; killed and replaced past the time bound or when it dies."""

    def __init__(self, timeout_s: float, mem_limit: int) -> None:
        self.timeout_s, self.mem_limit = timeout_s, mem_limit
        self._ctx = mp.get_context("fork")
        self._start()

    def _start(self) -> None:
        self.conn, child = self._ctx.Pipe()
        self.proc = self._ctx.Process(target=_worker, args=(child, self.mem_limit), daemon=True)
        self.proc.start()
        child.close()

    def run(self, path: Path) -> tuple[str, str]:
        try:
            self.conn.send(str(path))
            if self.conn.poll(self.timeout_s):
                result: tuple[str, str] = self.conn.recv()
                return result
            outcome = ("hang", f"no answer within {self.timeout_s:g} s")
        except (EOFError, BrokenPipeError, ConnectionResetError):
            self.proc.join(5)
            outcome = ("crash", f"worker exit code {self.proc.exitcode}")
        self._kill()
        self._start()
        return outcome

    def _kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join()
        self.conn.close()

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self.conn.send(None)
        self.proc.join(5)
        self._kill()


@dataclass
class Result:
    case: Case
    outcome: str
    detail: str
    seconds: float


def run_campaign(
    sources: dict[str, Path], cases: list[Case], *, work: Path, timeout_s: float = 20.0,
    mem_limit: int = 3 << 30, progress: bool = False,
) -> list[Result]:
    """Run ``cases`` against ``sources``; every mutated input is hashed before and after its read, and every
    source before and after the campaign (a changed source is reported as a ``modified`` result)."""
    from replay.sources import summary  # noqa: F401  (imported once here, inherited by the forked worker)

    before = {fmt: digest(p) for fmt, p in sources.items()}
    runner = Runner(timeout_s, mem_limit)
    results: list[Result] = []
    try:
        for i, case in enumerate(cases):
            d = work / f"c{case.id}"
            d.mkdir(parents=True)
            log = materialise(case, sources[case.fmt], d)
            h0 = digest(log)
            t = time.perf_counter()
            outcome, detail = runner.run(log)
            dt = time.perf_counter() - t
            if digest(log) != h0:
                outcome, detail = "modified", f"the input changed while read ({outcome})"
            results.append(Result(case, outcome, detail, dt))
            shutil.rmtree(d)
            if progress and (i + 1) % 500 == 0:
                bad = sum(r.outcome not in GOOD for r in results)
                print(f"  {i + 1}/{len(cases)} cases, {bad} bad", file=sys.stderr, flush=True)
    finally:
        runner.close()
    for fmt, p in sources.items():
        if digest(p) != before[fmt]:
            results.append(Result(Case(-1, fmt, "source", "storage", ()), "modified", "a source changed", 0.0))
    return results


def table(results: list[Result], by: str) -> str:
    """Outcome counts by ``by`` ("fmt" or "kind") as a fixed-width text table."""
    rows: dict[str, Counter[str]] = defaultdict(Counter)
    for r in results:
        rows[getattr(r.case, by)][r.outcome] += 1
    keys = [k for k in (FORMATS if by == "fmt" else KINDS) if k in rows] + sorted(set(rows) - set(FORMATS + KINDS))
    head = f"{by:<18}" + "".join(f"{o:>10}" for o in ("cases", *OUTCOMES))
    lines = [head]
    total: Counter[str] = Counter()
    for k in keys:
        c = rows[k]
        total.update(c)
        lines.append(f"{k:<18}{sum(c.values()):>10}" + "".join(f"{c[o]:>10}" for o in OUTCOMES))
    lines.append(f"{'all':<18}{sum(total.values()):>10}" + "".join(f"{total[o]:>10}" for o in OUTCOMES))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--cases", type=int, default=10_000, help="total cases (split evenly over the formats)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds per case before it counts as a hang")
    ap.add_argument("--mem-limit-gb", type=float, default=3.0, help="worker address-space limit, GiB (0: none)")
    ap.add_argument("--json", type=Path, help="also write the results (counts and non-good cases) here")
    ap.add_argument("--formats", help="run only these formats' cases (comma-separated), the same cases as in the "
                                      "full run of --cases and --seed")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _machine import cpu_model

    with tempfile.TemporaryDirectory(prefix="fuzz_logs_") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        sources = {fmt: write_source(fmt, root / "src") for fmt in FORMATS}
        cases = make_cases(sources, args.cases, args.seed)
        if args.formats:
            only = set(args.formats.split(","))
            unknown = only - set(FORMATS)
            if unknown:
                sys.exit(f"unknown format(s) {', '.join(sorted(unknown))} (expected {', '.join(FORMATS)})")
            cases = [c for c in cases if c.fmt in only]
        print(f"{len(cases)} cases over {len(sources)} sources "
              f"({', '.join(f'{f} {storage_file(p).stat().st_size // 1024} kB' for f, p in sources.items())})")
        results = run_campaign(sources, cases, work=root / "work", timeout_s=args.timeout,
                               mem_limit=int(args.mem_limit_gb * (1 << 30)), progress=True)
        wall = time.perf_counter() - t0
    print(table(results, "fmt"))
    print()
    print(table(results, "kind"))
    bad = [r for r in results if r.outcome not in GOOD]
    slow = max(results, key=lambda r: r.seconds)
    refusals = Counter(r.detail.split(":")[0] for r in results if r.outcome == "refused")
    print(f"\n{len(results)} cases in {wall:.0f} s ({1000 * wall / max(1, len(results)):.0f} ms/case); slowest case "
          f"{slow.seconds:.2f} s ({slow.case.fmt} {slow.case.kind}); {len(bad)} not read or refused cleanly")
    print("most frequent refusals:", "; ".join(f"{n}× {k}" for k, n in refusals.most_common(6)))
    for r in bad[:30]:
        print(f"  BAD {r.case.fmt} {r.case.kind} {r.case.ops[:3]}: {r.outcome}: {r.detail}")
    print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs; python {sys.version.split()[0]}")
    if args.json:
        args.json.write_text(json.dumps({
            "cases": len(results), "wall_s": wall,
            "by_format": {k: dict(v) for k, v in _count(results, "fmt").items()},
            "by_kind": {k: dict(v) for k, v in _count(results, "kind").items()},
            "bad": [{"fmt": r.case.fmt, "kind": r.case.kind, "ops": r.case.ops, "outcome": r.outcome,
                     "detail": r.detail} for r in bad],
        }, indent=1, default=list))
    if bad:
        sys.exit(1)


def _count(results: list[Result], by: str) -> dict[str, Counter[str]]:
    rows: dict[str, Counter[str]] = defaultdict(Counter)
    for r in results:
        rows[getattr(r.case, by)][r.outcome] += 1
    return rows


if __name__ == "__main__":
    main()
