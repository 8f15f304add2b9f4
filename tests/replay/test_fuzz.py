"""A seeded slice of the fuzz campaign (benchmarks/fuzz_logs.py): mutated copies of small logs in every format,
each read whole in a worker under a time bound; every one is read or refused with one line naming the file,
none hangs, none is modified. Plus the case the campaign found first: a garbage length that made a library ask
for an impossible buffer (a MemoryError traceback before)."""

from __future__ import annotations

import importlib.util
import struct
import sys
from collections import Counter
from pathlib import Path
from types import ModuleType

import pytest

from replay.errors import LogReadError
from replay.sources import open_log
from replay.sources.base import CORRUPT_LENGTH


def _harness() -> ModuleType:
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "fuzz_logs.py"
    spec = importlib.util.spec_from_file_location("fuzz_logs", path)
    assert spec is not None
    assert spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_logs"] = mod  # dataclasses look their module up by name
    spec.loader.exec_module(mod)
    return mod


fz = _harness()


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("fuzz_src")
    return {fmt: fz.write_source(fmt, root) for fmt in fz.FORMATS}


def test_every_source_reads_whole(sources: dict[str, Path]) -> None:
    for fmt, path in sources.items():
        assert fz.classify(path) == ("read", ""), fmt
        assert fz.read_whole(path) > 50, fmt


def test_a_seeded_slice_of_the_campaign_is_read_or_refused(sources, tmp_path: Path) -> None:
    cases = fz.make_cases(sources, 320, seed=16)
    assert len(cases) == 320
    results = fz.run_campaign(sources, cases, work=tmp_path, timeout_s=20.0)
    by_outcome = Counter(r.outcome for r in results)
    bad = [(r.case.fmt, r.case.kind, r.case.ops, r.outcome, r.detail) for r in results if r.outcome not in fz.GOOD]
    assert not bad, bad[:5]
    assert len(results) == len(cases)  # no "modified" entry for a source either
    assert by_outcome["refused"] > 100  # the mutations do damage
    kinds = Counter((r.case.fmt, r.case.kind) for r in results)
    for fmt in fz.FORMATS:
        assert kinds[(fmt, "truncate_boundary")] >= 5, fmt
        assert kinds[(fmt, "header")] >= 1, fmt
        assert kinds[(fmt, "summary_index")] >= 1, fmt
    assert all(kinds[(fmt, "crc")] >= 1 for fmt in ("mcap_ros2", "mcap_ros1", "rosbag2_mcap", "compressed_depth"))


def test_a_garbage_record_length_is_a_one_line_error(sources, tmp_path: Path) -> None:
    """The header record of an MCAP claims 2⁶² bytes: rosbags asked for that buffer (MemoryError), the mcap
    library finds no end magic there; either way one LogReadError naming the file."""
    data = bytearray(sources["mcap_ros2"].read_bytes())
    struct.pack_into("<Q", data, 9, 1 << 62)  # magic (8), opcode (1), then the length
    bad = tmp_path / "huge_length.mcap"
    bad.write_bytes(bytes(data))
    from replay.sources.rosbags_source import RosbagsSource

    with pytest.raises(LogReadError) as err, open_log(bad) as log:
        list(log.raw_messages())
    text = str(err.value)
    assert text.startswith(f"{bad}: ")
    assert "\n" not in text
    assert CORRUPT_LENGTH in text or "cannot read MCAP" in text
    with pytest.raises(LogReadError, match="length field asks for more memory"):
        RosbagsSource(bad, fmt="mcap", storage="mcap")


def test_a_corrupt_topic_row_in_rosbag2_storage_is_a_one_line_error(sources, tmp_path: Path) -> None:
    """The case the 10 000-case run found: a zeroed stretch of a rosbag2 sqlite3 file left a topic row without
    its name, and rosbags' lazily computed topic list raised a TypeError (sorting None with str). Here a name of
    the wrong type (a blob, which sqlite keeps as it is in a text column) does the same."""
    import shutil
    import sqlite3

    bag = tmp_path / "bag"
    shutil.copytree(sources["rosbag2_sqlite3"], bag)
    db = next(bag.glob("*.db3"))
    with sqlite3.connect(db) as con:
        con.execute("UPDATE topics SET name = X'2f74' WHERE id = 1")
    with pytest.raises(LogReadError) as err:
        open_log(bag)
    text = str(err.value)
    assert text.startswith(f"{bag}: cannot read the ros2 log's topic index: TypeError")
    assert "\n" not in text
