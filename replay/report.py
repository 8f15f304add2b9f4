"""The report's per-frame figures: flagged frames by reason (:func:`flag_counts`) and the PNG report
(:func:`write_png_report`); re-exported by :mod:`replay.pipeline`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from replay.errors import ReplayError
from replay.results import FrameResult
from virdo_est.files import atomic_write_figure

__all__ = ["filled_counts", "flag_counts", "write_png_report"]


def flag_counts(results: Sequence[FrameResult]) -> dict[str, int]:
    """Flagged frames by reason (their estimate's status value, e.g. ``out_of_envelope``), largest count first:
    the counts add up to the number of flagged frames."""
    counts: dict[str, int] = {}
    for r in results:
        if r.estimate.flagged:
            key = r.estimate.status.value
            counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def filled_counts(results: Sequence[FrameResult]) -> dict[str, int]:
    """{``frames``: frames with mesh vertices filled from their neighbours, ``vertices_max``: the most in one
    frame} (``ShapeEstimate.shape_filled``); {} when no frame had any."""
    filled = [r.estimate.shape_filled for r in results if r.estimate.shape_filled]
    return {"frames": len(filled), "vertices_max": max(filled)} if filled else {}


def write_png_report(results: Sequence[FrameResult], path: Path, *, truth_path: Path | None, title: str) -> None:
    """Deflection over time (estimate, and truth when known; flagged frames marked by reason), solver residual,
    latent code; atomic."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not results:
        raise ReplayError("no frame to plot")
    t0 = results[0].log_time_ns
    t = np.array([(r.log_time_ns - t0) / 1e9 for r in results])
    tip_est = np.array([float(np.linalg.norm(r.estimate.tip_deflection_m)) * 1e3 for r in results])
    reasons = np.array([r.estimate.status.value if r.estimate.flagged else ""
                        for r in results])
    resid = np.array([float(r.estimate.residual) for r in results])
    latent = np.stack([np.asarray(r.estimate.latent, dtype=np.float64) for r in results])
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ax = axes[0]
    ax.plot(t, tip_est, label="estimate", color="tab:blue")
    # flagged frames, one marker and colour per reason (the JSON report's ``flags``), on the deflection and the
    # residual
    markers = "xo^sv+D*<>"
    colours = ["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:grey"]
    for i, (reason, n) in enumerate(flag_counts(results).items()):
        sel = reasons == reason
        style = {"marker": markers[i % len(markers)], "color": colours[i % len(colours)], "linestyle": "none",
                 "markersize": 5, "fillstyle": "none"}
        ax.plot(t[sel], tip_est[sel], label=f"flagged: {reason} ({n})", **style)
        axes[1].plot(t[sel], np.maximum(resid[sel], 1e-12), **style)
    if truth_path is not None and truth_path.exists():
        with np.load(truth_path, allow_pickle=False) as z:
            keep = np.asarray(z["frame_written"], dtype=bool) if "frame_written" in z.files else None
            tt = np.asarray(z["frame_log_time_ns"], dtype=np.int64)
            tip_true = np.linalg.norm(np.asarray(z["tip_deflection_m"]), axis=1) * 1e3
        if keep is not None:
            tt, tip_true = tt[keep], tip_true[keep]
        ax.plot((tt - t0) / 1e9, tip_true, "--", color="k", label="ground truth")
    ax.set_ylabel("tip deflection (mm)")
    ax.legend(loc="upper right")
    ax.set_title(title)
    axes[1].semilogy(t, np.maximum(resid, 1e-12), color="tab:green")
    axes[1].set_ylabel("solver residual")
    for j in range(latent.shape[1]):
        axes[2].plot(t, latent[:, j], label=f"c[{j}]")
    axes[2].set_ylabel("latent contact feature")
    axes[2].set_xlabel("time since first frame (s)")
    axes[2].legend(loc="upper right", ncol=min(4, latent.shape[1]))
    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=100)
