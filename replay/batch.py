"""Replay a fleet of recordings: every log under a folder, one after the other or as Ray tasks.

:func:`replay_logs` is the library function behind ``virdo-est batch`` (and the notebook API): it replays each log
with the same pipeline as ``virdo-est replay`` (:func:`replay.pipeline.replay_log`) and writes, per log,
``OUT/<name>.annotated.mcap`` (an MCAP for every input format: ``mcap-ros1`` for a ROS 1 bag), ``OUT/<name>.rrd``
and ``OUT/<name>.report.json``, and ``OUT/batch.json`` for the whole run. :func:`discover_logs` finds the logs.

Engines:

- ``serial``: in this process, one log after the other (no Ray needed).
- ``ray``: one Ray task per log, declaring its resources (``num_cpus``, ``memory``) so that a cluster packs them;
  the model (and calibration) file's bytes are put in the object store once and every task reads them from there;
  the workers write the outputs to OUT themselves (on a cluster OUT, like the logs, must be a path every node
  sees: a shared file system). Ray is started locally (``num_cpus=workers``) when no address is given and no Ray
  is running in this process, and shut down after.

Failures are per log: a log that fails (bad input: its one-line error; any other exception: its type and message)
or whose worker process dies (killed, out of memory, node lost) is recorded ``failed`` with its error in
``batch.json``, the others go on. A dead worker's log is *reported failed*, not retried, unless ``retries`` > 0
(``--retries``; Ray then runs it again from the start, and only a worker's death is retried, never a bad log).
Either way no partial output is left at its paths: the sinks write under temporary names and rename when
complete; the temporary files of a worker killed before it could remove them are removed by the driver, and so
are the outputs of an earlier run at a failed log's paths (``OUT`` then holds the outputs of the logs that
``batch.json`` lists ``ok``).

A long single recording can also be split across workers (:func:`replay_sliced`, ``--slices N``): N time slices,
each estimated from ``warmup_s`` before its start (the warm-up frames discarded: the filter's state settles) and,
with RTS smoothing, up to ``overlap_s`` after its end (the backward pass sees the frames after the slice); the
driver writes the slices' estimates as one annotated log and one Rerun recording, as the serial replay would.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

from replay.errors import ReplayError
from virdo_est.files import atomic_write

Engine = Literal["serial", "ray"]
LOG_SUFFIXES = (".mcap", ".bag")
OUTPUT_SUFFIXES = (".annotated.mcap", ".rrd", ".report.json")
RAY_EXTRA_HINT = "pip install 'virdo-est[ray]'"


@dataclass(frozen=True)
class BatchOptions:
    """What ``virdo-est batch`` was asked to do (the replay options that make sense for many logs, and the
    engine's)."""

    model: str = "default"
    """A model file path, or ``default``."""
    calib: Path | None = None
    """A calibration TOML applied to every log (None: none)."""
    object_name: str | None = None
    """Which of the model's objects is held (None: per log, as ``replay`` decides)."""
    smooth: Literal["none", "rts"] = "none"
    """``rts``: the offline smoothing pass of ``replay --smooth rts``."""
    rrd: bool = True
    """Write ``OUT/<name>.rrd`` too."""
    engine: Engine = "serial"
    ray_address: str | None = None
    """A running Ray cluster (``ray.init(address=...)``: ``auto``, ``HOST:6379``, ``ray://HOST:10001``); None:
    a local Ray started for the run (or the one this process already started)."""
    workers: int | None = None
    """Tasks run at once (Ray: the local Ray's CPUs, and the most tasks in flight; None: the machine's cores
    locally, as many as the cluster packs otherwise). The serial engine has one."""
    retries: int = 0
    """Ray: times a log is run again when its worker process dies (never when the log itself fails)."""
    num_cpus: float = 1.0
    """CPUs each Ray task declares: the estimator uses one thread (the writer process beside it mostly waits)."""
    memory_bytes: int | None = 3 << 29
    """Memory each Ray task declares (bytes; None: none declared), 1.5 GiB: a replay's peak RSS here was 0.55 GiB
    (150 frames) and 0.79 GiB (1800 frames; with a truth sidecar the frames' shapes are kept for the comparison,
    ~145 kB a frame), its writer process's 0.49 GiB."""
    progress: bool = True
    """A progress bar over the logs on stderr."""
    use_truth: bool = True
    """Compare with a log's ``.truth.npz`` sidecar when it has one (the report's ``accuracy``)."""


@dataclass(frozen=True)
class SessionResult:
    """One log of a batch: ``status`` ``ok`` (its ``report``, the JSON report's dict) or ``failed`` (``error``,
    one line)."""

    log: str
    name: str
    status: Literal["ok", "failed"]
    error: str | None
    report: dict[str, Any] | None
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"log": self.log, "name": self.name, "status": self.status, "error": self.error,
                "report": self.report, "wall_s": self.wall_s}


@dataclass(frozen=True)
class BatchResult:
    """A whole batch (``to_dict`` is ``batch.json``)."""

    engine: Engine
    workers: int
    wall_s: float
    sessions: list[SessionResult]
    out: str

    @property
    def ok(self) -> bool:
        return all(s.status == "ok" for s in self.sessions)

    @property
    def sessions_per_hour(self) -> float:
        """Logs replayed successfully per hour of the batch's wall time."""
        done = sum(1 for s in self.sessions if s.status == "ok")
        return 3600.0 * done / self.wall_s if self.wall_s > 0 else math.inf

    def to_dict(self) -> dict[str, Any]:
        return {"engine": self.engine, "workers": self.workers, "wall_s": self.wall_s,
                "sessions_per_hour": self.sessions_per_hour, "out": self.out,
                "sessions": [s.to_dict() for s in self.sessions]}


# ---------------------------------------------------------------------------------------------------------
# discovery and names
# ---------------------------------------------------------------------------------------------------------
def is_rosbag2_folder(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def discover_logs(root: str | os.PathLike[str], *, exclude: Iterable[Path] = ()) -> list[Path]:
    """The logs under ``root`` (recursively, sorted): ``.mcap`` files, ``.bag`` files and rosbag2 folders (a
    folder holding ``metadata.yaml``, its storage files being part of it). Ignored: truth sidecars
    (``*.truth.npz``), annotated outputs (``*.annotated.mcap``/``.bag``), hidden entries (temporary files),
    the folders in ``exclude`` (the batch's OUT) and every other file. ``root`` may itself be one log."""
    root = Path(root)
    if not root.exists():
        raise ReplayError(f"{root}: no such folder")
    if root.is_file() or is_rosbag2_folder(root):
        return [root]
    skip = {p.resolve() for p in exclude}
    found: list[Path] = []

    def walk(folder: Path) -> None:
        for entry in sorted(folder.iterdir()):
            if entry.name.startswith(".") or entry.resolve() in skip:
                continue
            if entry.is_dir():
                if is_rosbag2_folder(entry):
                    found.append(entry)
                else:
                    walk(entry)
            elif entry.suffix in LOG_SUFFIXES and not entry.name.endswith((".annotated.mcap", ".annotated.bag")):
                found.append(entry)

    walk(root)
    return found


def output_names(logs: Sequence[Path], root: Path | None = None) -> list[str]:
    """Each log's output name: its path under ``root`` without the suffix, folders joined by ``__``
    (``day1/run.mcap`` → ``day1__run``); logs that would share a name keep their suffix (``run.mcap`` and
    ``run.bag`` → ``run.mcap``, ``run.bag``)."""

    def rel(log: Path) -> Path:
        if root is not None:
            with contextlib.suppress(ValueError):
                return log.resolve().relative_to(root.resolve())
        return Path(log.name)

    def join(p: Path) -> str:
        return "__".join(p.parts) or p.name

    stems = [join(rel(log).with_suffix("") if rel(log).suffix in LOG_SUFFIXES else rel(log)) for log in logs]
    names = [stem if stems.count(stem) == 1 else join(rel(log)) for stem, log in zip(stems, logs, strict=True)]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ReplayError(f"several logs would write OUT/{dup[0]}.*: give them distinct names")
    return names


def output_paths(out: Path, name: str, *, rrd: bool = True) -> dict[str, Path]:
    """A log's outputs in OUT: ``mcap``, ``rrd`` (when written) and ``json``."""
    paths = {"mcap": out / f"{name}.annotated.mcap", "json": out / f"{name}.report.json"}
    if rrd:
        paths["rrd"] = out / f"{name}.rrd"
    return paths


def remove_temporaries(out: Path, name: str) -> None:
    """Remove the temporary files (``.<output>.*``) that a writer killed before it could left for a log."""
    for suffix in OUTPUT_SUFFIXES:
        for tmp in out.glob(f".{name}{suffix}.*"):
            if tmp.is_dir():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)


def remove_outputs(out: Path, name: str) -> None:
    """Remove a log's outputs (those of an earlier run too) and its temporary files."""
    for suffix in OUTPUT_SUFFIXES:
        (out / f"{name}{suffix}").unlink(missing_ok=True)
    remove_temporaries(out, name)


# ---------------------------------------------------------------------------------------------------------
# one log (in this process, or in a Ray worker)
# ---------------------------------------------------------------------------------------------------------
def one_line(exc: BaseException) -> str:
    """A failure as one line: a domain error's message, else its type and message."""
    from replay.cli import domain_errors

    text = str(exc) if isinstance(exc, domain_errors()) else f"{type(exc).__name__}: {exc}"
    if isinstance(exc, FileNotFoundError) and exc.filename:
        text = f"no such file: {exc.filename}"
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    return first[:500]


def _cached_file(data: bytes, suffix: str) -> Path:
    """``data`` as a file in this machine's temp folder named by its hash (written once per machine, atomically):
    how a Ray worker turns the model bytes from the object store into the path ``load_model`` reads."""
    digest = hashlib.sha256(data).hexdigest()[:32]
    path = Path(tempfile.gettempdir()) / "virdo-est-batch" / f"{digest}{suffix}"
    if not path.is_file() or path.stat().st_size != len(data):
        atomic_write(path, data)
    return path


def replay_options(options: BatchOptions, *, model: str, calib: Path | None, **fields: Any) -> Any:
    """The :class:`~replay.pipeline.ReplayOptions` of one log of a batch (``fields``: outputs, window)."""
    from replay.pipeline import ReplayOptions

    return ReplayOptions(model=model, calib=calib, object_name=options.object_name, smooth=options.smooth,
                         use_truth=options.use_truth, progress=False, threads=1, **fields)


def _report_dict(report: Any, options: BatchOptions) -> dict[str, Any]:
    """The report as JSON, naming the model and calibration as given (not a worker's cached copy)."""
    d = report.to_dict()
    d["model"] = options.model
    d["options"] = {**d["options"], "model": options.model, "calib": None if options.calib is None
                    else str(options.calib)}
    return json.loads(json.dumps(d, default=str))


def replay_one(log: Path, name: str, out: Path, options: BatchOptions, *, model: str | None = None,
               calib: Path | None = None) -> SessionResult:
    """Replay one log of a batch into OUT; a failure is returned as a ``failed`` result (one line), never
    raised (but KeyboardInterrupt is). ``model``/``calib``: local copies to read instead of the options'."""
    from replay.pipeline import replay_log

    t0 = time.perf_counter()
    paths = output_paths(out, name, rrd=options.rrd)
    try:
        opts = replay_options(options, model=model or options.model, calib=calib or options.calib,
                              mcap=paths["mcap"], rrd=paths.get("rrd"))
        report = replay_log(log, opts)
        d = _report_dict(report, options)
        d["outputs"]["json"] = str(paths["json"])
        atomic_write(paths["json"], json.dumps(d, indent=2) + "\n")
    except Exception as exc:
        remove_outputs(out, name)
        return SessionResult(str(log), name, "failed", one_line(exc), None, time.perf_counter() - t0)
    return SessionResult(str(log), name, "ok", None, d, time.perf_counter() - t0)


def _ray_replay_one(log: str, name: str, out: str, options: BatchOptions, *, model: bytes | None,
                    calib: bytes | None) -> SessionResult:
    """A Ray task: the model and calibration come as the object store's bytes (None: read the options' path)."""
    return replay_one(Path(log), name, Path(out), options,
                      model=None if model is None else str(_cached_file(model, ".safetensors")),
                      calib=None if calib is None else _cached_file(calib, ".toml"))


# ---------------------------------------------------------------------------------------------------------
# engines
# ---------------------------------------------------------------------------------------------------------
def import_ray() -> Any:
    """``ray``, or a one-line error saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ReplayError(f"--engine ray needs Ray, which is not installed: {RAY_EXTRA_HINT}") from None
    return ray


@contextlib.contextmanager
def ray_session(address: str | None, workers: int | None) -> Iterator[Any]:
    """Ray for a run: the one this process already runs, else the cluster at ``address``, else a local Ray with
    ``workers`` CPUs (no dashboard, no usage report); shut down after when started here."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    kwargs: dict[str, Any] = {"log_to_driver": False}
    if address is None:
        kwargs.update(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False)
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise ReplayError(f"cannot start {where}: {one_line(exc)}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _progress(total: int, enabled: bool, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="log", dynamic_ncols=True)


def _run_serial(jobs: list[tuple[Path, str]], out: Path, options: BatchOptions) -> list[SessionResult]:
    results = []
    with _progress(len(jobs), options.progress, "replaying") as bar:
        for log, name in jobs:
            results.append(replay_one(log, name, out, options))
            bar.update(1)
    return results


def _file_bytes(path: Path | None, what: str) -> bytes | None:
    if path is None:
        return None
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ReplayError(f"{what} {path}: cannot read it ({exc.strerror or exc})") from None


def _model_path(model: str) -> Path:
    from virdo_est.model.io import default_model_path

    return default_model_path() if model == "default" else Path(model)


def _check_fits(ray: Any, options: BatchOptions) -> int:
    """The tasks the cluster runs at once (its CPUs ÷ a task's, or ``workers``); a one-line error when one task's
    declared resources exceed the whole cluster's (Ray would wait for them for ever)."""
    have = ray.cluster_resources()
    cpus, memory = float(have.get("CPU", 0.0)), float(have.get("memory", 0.0))
    if options.num_cpus > cpus:
        raise ReplayError(f"each replay task declares {options.num_cpus:g} CPUs; the Ray cluster has {cpus:g}")
    if options.memory_bytes is not None and options.memory_bytes > memory:
        raise ReplayError(f"each replay task declares {options.memory_bytes / 2**30:.1f} GiB of memory; the Ray "
                          f"cluster has {memory / 2**30:.1f} GiB")
    return options.workers or max(1, int(cpus // options.num_cpus))


def _run_ray(jobs: list[tuple[Path, str]], out: Path, options: BatchOptions) -> tuple[list[SessionResult], int]:
    model = _file_bytes(_model_path(options.model), "--model")
    calib = _file_bytes(options.calib, "--calib")
    with ray_session(options.ray_address, options.workers) as ray:
        workers = _check_fits(ray, options)
        model_ref, calib_ref = ray.put(model), ray.put(calib)
        task = ray.remote(_ray_replay_one).options(
            num_cpus=options.num_cpus, memory=options.memory_bytes, max_retries=options.retries,
            retry_exceptions=False, name="virdo-est-replay",
        )
        results: dict[int, SessionResult] = {}
        started: dict[int, float] = {}
        pending: dict[Any, int] = {}
        queue = list(range(len(jobs)))
        window = options.workers or len(jobs)
        with _progress(len(jobs), options.progress, "replaying") as bar:
            while queue or pending:
                while queue and len(pending) < window:
                    i = queue.pop(0)
                    log, name = jobs[i]
                    started[i] = time.perf_counter()
                    pending[task.remote(str(log), name, str(out), options, model=model_ref, calib=calib_ref)] = i
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    i = pending.pop(ref)
                    try:
                        results[i] = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the worker died (killed, OOM, node lost)
                        log, name = jobs[i]
                        remove_outputs(out, name)
                        results[i] = SessionResult(
                            str(log), name, "failed", f"the Ray worker replaying it died ({_ray_error(exc)})", None,
                            time.perf_counter() - started[i],
                        )
                    bar.update(1)
    return [results[i] for i in range(len(jobs))], workers


def _ray_error(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"[:300]


# ---------------------------------------------------------------------------------------------------------
# the API
# ---------------------------------------------------------------------------------------------------------
def replay_logs(
    logs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    options: BatchOptions | None = None,
    *,
    root: str | os.PathLike[str] | None = None,
    slices: int = 1,
    warmup_s: float = 2.0,
    overlap_s: float = 2.0,
) -> BatchResult:
    """Replay ``logs`` into the folder ``out`` (created) and write ``out/batch.json``; the notebook API.

    Every log is replayed whatever happens to the others; ``BatchResult.sessions`` holds one result per log, in
    the order given (``report``: the JSON report's dict of an ``ok`` one). ``root``: the folder the output names
    are relative to (:func:`output_names`). ``slices`` > 1: each log is split into that many time slices run
    at once (:func:`replay_sliced`), the logs one after the other.
    """
    opts = options or BatchOptions()
    if opts.engine not in ("serial", "ray"):
        raise ReplayError(f"--engine {opts.engine!r}: choose serial or ray")
    if opts.workers is not None and opts.workers < 1:
        raise ReplayError(f"--workers {opts.workers}: must be >= 1")
    paths = [Path(p) for p in logs]
    for p in paths:
        if not p.exists():
            raise ReplayError(f"{p}: no such log file or folder")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReplayError(f"--out {out}: not a folder")
    for p in paths:
        if out.resolve() == p.resolve() or p.resolve() in out.resolve().parents:
            raise ReplayError(f"--out {out}: inside the log {p}")
    if opts.model != "default" and not Path(opts.model).is_file():
        raise ReplayError(f"--model {opts.model}: no such file")
    if opts.engine == "ray":
        import_ray()  # the missing extra is named before any work
    out.mkdir(parents=True, exist_ok=True)
    names = output_names(paths, Path(root) if root is not None else None)
    jobs = list(zip(paths, names, strict=True))
    t0 = time.perf_counter()
    workers = 1 if opts.engine == "serial" else (opts.workers or slices)
    if slices > 1:  # one Ray for all the logs' slices
        ray_ctx = ray_session(opts.ray_address, opts.workers or slices) if opts.engine == "ray" else None
        with ray_ctx or contextlib.nullcontext():
            sessions = [_sliced_session(log, name, out, opts, slices=slices, warmup_s=warmup_s,
                                        overlap_s=overlap_s) for log, name in jobs]
    elif opts.engine == "ray":
        sessions, workers = _run_ray(jobs, out, opts)
    else:
        sessions = _run_serial(jobs, out, opts)
    for name in names:  # what a killed attempt of a retried log may have left (every task has finished)
        remove_temporaries(out, name)
    result = BatchResult(opts.engine, workers, time.perf_counter() - t0, sessions, str(out))
    atomic_write(out / "batch.json", json.dumps(result.to_dict(), indent=2) + "\n")
    return result


def replay_folder(folder: str | os.PathLike[str], out: str | os.PathLike[str],
                  options: BatchOptions | None = None, **kwargs: Any) -> BatchResult:
    """:func:`replay_logs` over :func:`discover_logs` of ``folder`` (OUT left out when inside it)."""
    folder = Path(folder)
    logs = discover_logs(folder, exclude=[Path(out)])
    if not logs:
        raise ReplayError(f"{folder}: no log found (.mcap, .bag or rosbag2 folder)")
    return replay_logs(logs, out, options, root=folder if folder.is_dir() else folder.parent, **kwargs)


# ---------------------------------------------------------------------------------------------------------
# one long log in time slices
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Slice:
    """A time slice of a log (log time, ns): frames ``start_ns <= t < end_ns`` kept."""

    index: int
    start_ns: int | None
    end_ns: int | None


def time_slices(start_ns: int, end_ns: int, n: int) -> list[Slice]:
    """``n`` slices of equal duration covering the log; the first open at the start, the last at the end."""
    if n < 1:
        raise ReplayError(f"--slices {n}: must be >= 1")
    cuts = [start_ns + (end_ns - start_ns) * k // n for k in range(1, n)]
    bounds: list[int | None] = [None, *cuts, None]
    return [Slice(k, bounds[k], bounds[k + 1]) for k in range(n)]


def _slice_task(log: str, options: BatchOptions, sl: Slice, *, model: bytes | None, calib: bytes | None,
                warmup_ns: int, overlap_ns: int) -> tuple[dict[str, Any], list[Any]]:
    """Estimate one slice (no output written): its report's dict and its frames' outputs, in frame order."""
    from replay.pipeline import replay_log

    frames: list[Any] = []
    opts = replay_options(
        options,
        model=options.model if model is None else str(_cached_file(model, ".safetensors")),
        calib=options.calib if calib is None else _cached_file(calib, ".toml"),
        start_ns=sl.start_ns, end_ns=sl.end_ns, warmup_ns=warmup_ns if sl.start_ns is not None else 0,
        overlap_ns=overlap_ns if options.smooth == "rts" and sl.end_ns is not None else 0,
        on_frame=frames.append,
    )
    report = replay_log(Path(log), opts)
    if not options.rrd:  # the clouds are only for the Rerun recording
        import numpy as np

        frames = [replace(f, cloud_m=np.zeros((0, 3), dtype=np.float32)) for f in frames]
    return _report_dict(report, options), frames


def replay_sliced(
    log: str | os.PathLike[str],
    out: str | os.PathLike[str],
    options: BatchOptions | None = None,
    *,
    name: str | None = None,
    slices: int = 2,
    warmup_s: float = 2.0,
    overlap_s: float = 2.0,
) -> dict[str, Any]:
    """Replay one log as ``slices`` time slices estimated at once (Ray tasks with ``engine="ray"``, else one
    after the other) and write its outputs in OUT as one replay would; returns the report's dict (also written
    as ``OUT/<name>.report.json``), with each slice's report under ``slices``.

    Each slice is estimated from ``warmup_s`` before its start, those frames discarded; with ``smooth="rts"``
    also ``overlap_s`` past its end (each slice smoothed on its own, the overlap discarded). The estimates
    differ from the serial replay's by what the filter still remembers of its start after the warm-up (see the
    README's figures). Raises like ``replay_log`` for a bad log.
    """
    from replay.sources import open_log
    from replay.topics import TopicOverrides, select_topics
    from replay.writeout import WriteOptions, write_outputs
    from virdo_est.model.io import load_model

    opts = options or BatchOptions()
    log = Path(log)
    out = Path(out)
    name = name or output_names([log])[0]
    paths = output_paths(out, name, rrd=opts.rrd)
    if not log.exists():
        raise ReplayError(f"{log}: no such log file or folder")
    with open_log(log) as source:
        start, end = source.start_ns, source.end_ns
        selection = select_topics(source, TopicOverrides(), require_wrench=False, warn=False)
    if start is None or end is None:
        raise ReplayError(f"{log}: the log holds no message")
    parts = time_slices(int(start), int(end) + 1, slices)
    warmup_ns, overlap_ns = int(warmup_s * 1e9), int(overlap_s * 1e9)
    t0 = time.perf_counter()

    with contextlib.ExitStack() as stack:
        if opts.engine == "ray":
            ray = stack.enter_context(ray_session(opts.ray_address, opts.workers or slices))
            _check_fits(ray, opts)
            task = ray.remote(_slice_task).options(num_cpus=opts.num_cpus, memory=opts.memory_bytes,
                                                   max_retries=opts.retries, retry_exceptions=False)
            model_ref = ray.put(_file_bytes(_model_path(opts.model), "--model"))
            calib_ref = ray.put(_file_bytes(opts.calib, "--calib"))
            refs = [task.remote(str(log), opts, sl, model=model_ref, calib=calib_ref, warmup_ns=warmup_ns,
                            overlap_ns=overlap_ns) for sl in parts]

            def get(k: int) -> tuple[dict[str, Any], list[Any]]:
                try:
                    return ray.get(refs[k])
                except ray.exceptions.RayTaskError as exc:  # the slice's own error, as one line
                    cause = getattr(exc, "cause", None) or exc
                    raise ReplayError(f"slice {k}: {one_line(cause)}") from None
                except ray.exceptions.RayError as exc:
                    raise ReplayError(f"{log}: slice {k}: the Ray worker died ({_ray_error(exc)})") from None
        else:
            def get(k: int) -> tuple[dict[str, Any], list[Any]]:
                return _slice_task(str(log), opts, parts[k], model=None, calib=None, warmup_ns=warmup_ns,
                                   overlap_ns=overlap_ns)

        reports: list[dict[str, Any]] = []

        def frames() -> Iterator[Any]:  # the slices' outputs in order, each as soon as its slice is done
            for k in range(len(parts)):
                rep, outs = get(k)
                rep["ready_s"] = time.perf_counter() - t0  # when the driver had it (from the start)
                reports.append(rep)
                yield from outs

        stream = frames()
        first = next(stream)  # the first slice's report names the object (for the colour scale)
        model = load_model(opts.model)
        info = model.objects[model.object_index(reports[0]["object"])]
        scale = _deflection_scale(info, opts)
        t_write = time.perf_counter()
        try:
            outputs = write_outputs(
                log, _chain_first(first, stream), selection=selection,
                options=WriteOptions(rrd=paths.get("rrd"), mcap=paths["mcap"], time_source="header"),
                object_frame=reports[0]["object_frame"], deflection_scale_m=scale,
            )
        except BaseException:
            remove_outputs(out, name)
            raise
        write_s = time.perf_counter() - t_write
    wall = time.perf_counter() - t0
    report = _stitched_report(str(log), reports, wall=wall, write_s=write_s, outputs=outputs, options=opts)
    report["outputs"]["json"] = str(paths["json"])
    atomic_write(paths["json"], json.dumps(report, indent=2) + "\n")
    return report


def _chain_first(first: Any, rest: Iterator[Any]) -> Iterator[Any]:
    yield first
    yield from rest


def _deflection_scale(info: Any, options: BatchOptions) -> float:
    import numpy as np

    from replay.pipeline import deflection_scale_for

    nominal = np.asarray(info.mesh_vertices, dtype=np.float64) * float(info.scale_m) + np.asarray(
        info.center_m, dtype=np.float64)
    return deflection_scale_for(replay_options(options, model=options.model, calib=None), nominal)


def _stitched_report(log: str, reports: list[dict[str, Any]], *, wall: float, write_s: float,
                     outputs: dict[str, str], options: BatchOptions) -> dict[str, Any]:
    """One report for the slices: counts and durations summed, accuracy averaged over the frames."""
    frames = sum(int(r["frames"]) for r in reports)
    duration = sum(float(r["duration_s"]) for r in reports)
    accuracy = None
    if all(r.get("accuracy") for r in reports):
        n = [float(r["accuracy"]["frames_compared"]) for r in reports]
        keys = [k for k in reports[0]["accuracy"] if k.endswith("_mean")]
        accuracy = {k: sum(w * float(r["accuracy"][k]) for w, r in zip(n, reports, strict=True)) / sum(n)
                    for k in keys}
        accuracy["frames_compared"] = sum(n)
    return {
        "log": log,
        "frames": frames,
        "frames_estimated": sum(int(r["frames_estimated"]) for r in reports),
        "frames_flagged": sum(int(r["frames_flagged"]) for r in reports),
        "wall_s": wall,
        "write_s": write_s,
        "fps": frames / wall if wall > 0 else math.inf,
        "realtime_factor": duration / wall if wall > 0 else math.inf,
        "duration_s": duration,
        "object": reports[0]["object"],
        "object_frame": reports[0]["object_frame"],
        "model": options.model,
        "smooth": options.smooth,
        "accuracy": accuracy,
        "outputs": dict(outputs),
        "engine": options.engine,
        "slices": reports,
    }


def _sliced_session(log: Path, name: str, out: Path, options: BatchOptions, *, slices: int, warmup_s: float,
                    overlap_s: float) -> SessionResult:
    t0 = time.perf_counter()
    try:
        report = replay_sliced(log, out, options, name=name, slices=slices, warmup_s=warmup_s, overlap_s=overlap_s)
    except Exception as exc:
        remove_outputs(out, name)
        return SessionResult(str(log), name, "failed", one_line(exc), None, time.perf_counter() - t0)
    return SessionResult(str(log), name, "ok", None, report, time.perf_counter() - t0)


__all__ = [
    "BatchOptions",
    "BatchResult",
    "SessionResult",
    "discover_logs",
    "replay_folder",
    "replay_logs",
    "replay_sliced",
    "time_slices",
]
