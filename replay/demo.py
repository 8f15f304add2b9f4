"""The demo behind ``virdo-est demo``: a simulated session replayed with the default model, end to end."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from replay.errors import ReplayError
from replay.pipeline import ReplayOptions, ReplayReport, replay_log


@dataclass(frozen=True)
class DemoResult:
    """Where the demo wrote what, and the replay report."""

    session: Path
    truth: Path
    rrd: Path
    mcap: Path
    png: Path
    json: Path
    report: ReplayReport
    simulate_s: float

    def summary(self) -> str:
        """A few lines for the terminal: accuracy, speed, and how to open the outputs."""
        r = self.report
        lines = [
            f"simulated {r.frames} frames of {r.object} in {self.simulate_s:.1f} s -> {self.session}",
            f"replayed at {r.fps:.1f} frames/s ({r.realtime_factor:.2f}x real time; "
            f"{r.realtime_factor_after_start:.2f}x after the {r.stage_s.get('start', 0.0):.1f} s start-up), "
            f"{r.frames_flagged} frame(s) flagged, smoothing: {r.smooth}",
        ]
        if r.accuracy is not None:
            a = r.accuracy
            lines.append(
                f"accuracy vs ground truth: CD x1e3 {a['cd_mean'] * 1e3:.3f} (normalised frame), mean deflection "
                f"error {a['deflection_err_m_mean'] * 1e3:.2f} mm, tip deflection error "
                f"{a['tip_deflection_err_m_mean'] * 1e3:.2f} mm (true tip deflection "
                f"{a['tip_deflection_m_mean'] * 1e3:.1f} mm on average)"
            )
        lines += [
            "outputs:",
            f"  {self.rrd}    open with:  rerun {self.rrd}",
            f"  {self.mcap}    open in Foxglove (File > Open local file), or any ROS 2 MCAP reader",
            f"  {self.png}    deflection over time, residual, latent",
            f"  {self.json}    the replay report",
        ]
        return "\n".join(lines)


def run_demo(
    out_dir: str | Path,
    *,
    object_name: str | None = None,
    frames: int = 90,
    model: str = "default",
    smooth: str = "rts",
    seed: int = 0,
) -> DemoResult:
    """Simulate ``frames`` depth frames of a tool known to ``model``, replay them, write every output."""
    from replay.simulate import SessionConfig, simulate_session
    from virdo_est.model.io import load_model

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = load_model(model)
    names = [o.name for o in m.objects]
    obj = object_name or names[0]
    if obj not in names:
        raise ReplayError(f"--object {obj!r}: the model knows {', '.join(names)}")
    session = out / "session.mcap"
    t0 = time.perf_counter()
    info = simulate_session(session, config=SessionConfig(object=obj, frames=frames, seed=seed, overwrite=True))
    simulate_s = time.perf_counter() - t0
    log, truth = info.log_path, info.truth_path
    rrd, mcap = out / "session.rrd", out / "session.annotated.mcap"
    png, js = out / "session.report.png", out / "session.report.json"
    report = replay_log(
        log,
        ReplayOptions(
            model=model,
            object_name=obj,
            smooth=smooth,  # type: ignore[arg-type]
            rrd=rrd,
            mcap=mcap,
            png_report=png,
            json_report=js,
            truth=truth,
        ),
    )
    return DemoResult(log, truth, rrd, mcap, png, js, report, simulate_s)
