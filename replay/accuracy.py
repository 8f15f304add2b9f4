"""The accuracy of a replay against the simulator's ground-truth sidecar (``.truth.npz``): which truth frame each
result is (:func:`match_truth_frames`) and the figures of the report's ``accuracy`` (:func:`accuracy_against_truth`);
re-exported by :mod:`replay.pipeline`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from replay.errors import ReplayError
from replay.results import FrameResult

F64 = NDArray[np.float64]

__all__ = ["accuracy_against_truth", "match_truth_frames"]


def match_truth_frames(
    results: Sequence[FrameResult], log_times: NDArray[np.int64], stamps: NDArray[np.int64] | None,
    keep: NDArray[np.bool_],
) -> dict[int, tuple[int, str]]:
    """Which truth frame each result is: ``{result index: (truth index, "stamp" | "log_time")}``.

    Frames are identified by their header stamps, as everywhere in ROS (a log re-recorded through another rig keeps
    them; receive times move by milliseconds): a result is the truth frame whose ``frame_stamp_ns`` is nearest its
    ``stamp_ns``, within half a frame period (the median spacing of the truth's frames). Stamp-less data (a stamp of
    0, or a sidecar without ``frame_stamp_ns``) is matched the same way by log time. Truth frames not written to the
    log (``keep`` False) match nothing; each truth frame matches one result at most (the nearest)."""
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return {}
    candidates: list[tuple[int, int, int, str]] = []  # (distance, result, truth, by)
    for by, clock in (("stamp", stamps), ("log_time", log_times)):
        if clock is None:
            continue
        t = clock[idx]
        order = np.argsort(t, kind="stable")
        t_sorted, i_sorted = t[order], idx[order]
        gaps = np.diff(t_sorted)
        gaps = gaps[gaps > 0]
        half = int(np.median(gaps)) // 2 if gaps.size else np.iinfo(np.int64).max
        for k, r in enumerate(results):
            own = int(r.stamp_ns) if by == "stamp" else int(r.log_time_ns)
            if by == "stamp" and own == 0:
                continue
            if by == "log_time" and stamps is not None and int(r.stamp_ns) != 0:
                continue  # stamped: matched by stamp or not at all
            j = int(np.searchsorted(t_sorted, own))
            near = [c for c in (j - 1, j) if 0 <= c < len(t_sorted)]
            c = min(near, key=lambda c: abs(int(t_sorted[c]) - own))
            dist = abs(int(t_sorted[c]) - own)
            if dist <= half:
                candidates.append((dist, k, int(i_sorted[c]), by))
    out: dict[int, tuple[int, str]] = {}
    taken: set[int] = set()
    for _dist, k, i, by in sorted(candidates):
        if k not in out and i not in taken:
            out[k] = (i, by)
            taken.add(i)
    return out


def accuracy_against_truth(results: Sequence[FrameResult], truth_path: Path, *, scale_m: float) -> dict[str, float]:
    """Accuracy of the estimates against the simulator's sidecar, frames matched as :func:`match_truth_frames`
    says (by header stamp, log time for stamp-less frames; ``frames_matched_by_stamp`` and
    ``frames_matched_by_log_time`` count which was used).

    ``cd_mean``: mean over frames of the bidirectional mean-squared Chamfer distance between area-uniform
    samples of the estimated deformed mesh and the true deformed surface (the sidecar's dense
    ``surface_points_m``, else its vertices; as many samples on each side), in the model's normalised frame
    (÷ ``scale_m``²);
    ``deflection_err_m_mean``: mean over frames and true surface vertices of ‖estimated − true deflection‖ (m),
    the estimate taken at the nominal vertex nearest each true vertex; ``tip_deflection_err_m_mean``: the same
    at the tip vertex (m); ``tip_deflection_m_mean``: the mean true tip deflection (m), for scale. Every frame
    with an estimate is compared, flagged ones included (their estimate is the filter's prediction), and
    ``frames_compared_flagged`` counts those.
    """
    from scipy.spatial import cKDTree

    from virdo_est.meshing import SurfaceMesh, sample_surface
    from virdo_est.metrics import chamfer_distance

    with np.load(truth_path, allow_pickle=False) as z:
        need = ("frame_log_time_ns", "vertices_m", "deflection_m", "nominal_vertices_m", "tip_vertex")
        missing = [k for k in need if k not in z.files]
        if missing:
            raise ReplayError(f"{truth_path}: not a session truth file (missing {', '.join(missing)})")
        log_times = np.asarray(z["frame_log_time_ns"], dtype=np.int64)
        stamps = np.asarray(z["frame_stamp_ns"], dtype=np.int64) if "frame_stamp_ns" in z.files else None
        written = np.asarray(z["frame_written"], dtype=bool) if "frame_written" in z.files else None
        # dense, area-uniform samples of the true surface when the sidecar has them (no mesh-resolution floor)
        true_v = z["surface_points_m"] if "surface_points_m" in z.files else z["vertices_m"]
        true_d = z["deflection_m"]
        nominal = np.asarray(z["nominal_vertices_m"], dtype=np.float64)
        tip = int(z["tip_vertex"])
        loaded = np.asarray(z["frame_loaded"], dtype=bool) if "frame_loaded" in z.files else None
        true_faces = np.asarray(z["faces"], dtype=np.int64) if "faces" in z.files else None
        true_mesh_v = z["vertices_m"]
    keep = np.ones(len(log_times), dtype=bool) if written is None else written
    matches = match_truth_frames(results, log_times, stamps, keep)
    cds: list[float] = []
    derr: list[float] = []
    terr: list[float] = []
    tip_true: list[float] = []
    nn: NDArray[np.int64] | None = None
    surf_sq: list[float] = []
    nominal_sq: list[float] = []
    is_loaded: list[bool] = []
    tip_est: list[float] = []
    n_flagged = 0
    for k, r in enumerate(results):
        est = r.estimate
        i = matches.get(k, (None, ""))[0]
        if i is None:
            continue
        n_flagged += int(est.flagged)
        verts = np.asarray(est.vertices_m, dtype=np.float64)
        if nn is None:
            est_nominal = verts - np.asarray(est.deflection_m, dtype=np.float64)
            nn = cKDTree(est_nominal).query(nominal)[1].astype(np.int64)
        tv = np.asarray(true_v[i], dtype=np.float64)
        faces = np.asarray(est.faces)
        est_mesh = SurfaceMesh((verts / scale_m).astype(np.float32), faces.astype(np.int32))
        est_pts = (
            sample_surface(est_mesh, len(tv), rng=np.random.default_rng(i), mode="area").astype(np.float64)
            if len(faces) else verts / scale_m
        )
        cds.append(float(chamfer_distance(est_pts, tv / scale_m)))
        ed = np.asarray(est.deflection_m, dtype=np.float64)[nn]
        td = np.asarray(true_d[i], dtype=np.float64)
        derr.append(float(np.linalg.norm(ed - td, axis=1).mean()))
        terr.append(float(np.linalg.norm(ed[tip] - td[tip])))
        tip_true.append(float(np.linalg.norm(td[tip])))
        # the estimated surface's distance to the true surface (its triangles), and the undeformed shape's
        if true_faces is not None:
            d_est, d_nom = _distances_to_mesh(np.asarray(true_mesh_v[i], np.float64), true_faces,
                                              verts, verts - np.asarray(est.deflection_m, dtype=np.float64))
            surf_sq.append(float(np.mean(d_est**2)))
            nominal_sq.append(float(np.mean(d_nom**2)))
        is_loaded.append(True if loaded is None else bool(loaded[i]))
        tip_est.append(float(np.linalg.norm(np.asarray(est.tip_deflection_m, dtype=np.float64))))
    if not cds:
        raise ReplayError(
            f"{truth_path}: no estimated frame matches a frame of the truth file (by header stamp, or log time for "
            "stamp-less frames, within half a frame period)"
        )
    by = [matches[k][1] for k in range(len(results)) if k in matches]
    return {
        "frames_compared": float(len(cds)),
        "frames_matched_by_stamp": float(by.count("stamp")),
        "frames_matched_by_log_time": float(by.count("log_time")),
        "frames_compared_flagged": float(n_flagged),
        "cd_mean": float(np.mean(cds)),
        "cd_median": float(np.median(cds)),
        "deflection_err_m_mean": float(np.mean(derr)),
        "tip_deflection_err_m_mean": float(np.mean(terr)),
        "tip_deflection_m_mean": float(np.mean(tip_true)),
        **_deflection_accuracy(terr=np.array(terr), tip_true=np.array(tip_true), tip_est=np.array(tip_est),
                               loaded=np.array(is_loaded), surf_sq=np.array(surf_sq),
                               nominal_sq=np.array(nominal_sq)),
    }


def _deflection_accuracy(
    *, terr: F64, tip_true: F64, tip_est: F64, loaded: NDArray[np.bool_], surf_sq: F64, nominal_sq: F64
) -> dict[str, float]:
    """The figures a user reads, per frame arrays in metres: over loaded frames the tip error and its
    fraction of the true tip deflection (a ratio of means); over unloaded frames the mean estimated tip
    deflection (the bend at rest, 0 for an elastic tool); the RMS distance of the estimated mesh's vertices to
    the true deformed mesh's triangles, and of the undeformed mesh's vertices (what assuming no deformation
    would give). NaN where no frame."""
    nan = float("nan")
    on = loaded
    off = ~loaded
    return {
        "frames_loaded": float(on.sum()),
        "tip_deflection_err_m_loaded": float(terr[on].mean()) if on.any() else nan,
        "tip_deflection_m_loaded": float(tip_true[on].mean()) if on.any() else nan,
        "tip_deflection_err_frac": float(terr[on].mean() / tip_true[on].mean())
        if on.any() and tip_true[on].mean() > 0 else nan,
        "bend_at_rest_m_mean": float(tip_est[off].mean()) if off.any() else nan,
        "surface_err_m_rms": float(np.sqrt(surf_sq.mean())) if len(surf_sq) else nan,
        "nominal_surface_err_m_rms": float(np.sqrt(nominal_sq.mean())) if len(nominal_sq) else nan,
    }


def _distances_to_mesh(V: F64, F: NDArray[np.int64], *points: F64) -> list[F64]:
    """Exact point-to-triangle distances (m) of each point set (N, 3) to the mesh (V, F) (open3d's
    RaycastingScene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor.from_numpy(np.ascontiguousarray(V, np.float32)),
                        o3d.core.Tensor.from_numpy(np.ascontiguousarray(F, np.uint32)))
    return [scene.compute_distance(o3d.core.Tensor.from_numpy(np.ascontiguousarray(p, np.float32))).numpy()
            .astype(np.float64) for p in points]
