"""What every benchmark prints about the machine it ran on (the scripts import this from their own folder)."""

from __future__ import annotations

import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def speed_probe() -> dict[str, float]:
    """Three fixed workloads, best of three runs each (~1 s in all), so that figures measured on one host at
    different times (a shared host's speed varied 1.8× between sessions here) can be compared:
    ``python_ms`` (3 M additions in a Python loop), ``torch_ms`` (2000 tanh((300×64)·(64×64)) products, one
    thread) and ``memory_GBps`` (a 160 MB numpy array read and written once)."""
    import time

    import numpy as np

    def best(fn: object, runs: int = 3) -> float:
        out = []
        for _ in range(runs):
            t = time.perf_counter()
            fn()  # type: ignore[operator]
            out.append(time.perf_counter() - t)
        return min(out)

    def py_loop() -> None:
        s = 0
        for i in range(3_000_000):
            s += i

    probe: dict[str, float] = {"python_ms": 1e3 * best(py_loop)}
    try:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        x, w = torch.randn(300, 64), torch.randn(64, 64)

        def mm() -> None:
            for _ in range(2000):
                torch.tanh(x @ w)

        probe["torch_ms"] = 1e3 * best(mm)
        torch.set_num_threads(threads)
    except ImportError:
        pass
    a = np.ones(20_000_000)
    b = np.empty_like(a)
    probe["memory_GBps"] = 2 * a.nbytes / 1e9 / best(lambda: np.multiply(a, 1.0001, out=b))
    return {k: round(v, 1) for k, v in probe.items()}
