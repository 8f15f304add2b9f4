"""FEM and dataset timings per built-in tool, with scikit-fem's P2 assembly as the baseline (a ratio).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/dataset.py [--tools spatula,ruler] [--size 0.003] [--repeat 10]

Prints, per tool: tets, P2 DOFs, mesh / assemble / factorise seconds, the median back-substitution (one load
case, including the reaction check), 25k SDF samples, and for the first tool the scikit-fem assembly time of
the same stiffness and the ratio. The machine (CPU, cores, load average) is printed first: on a shared
machine the load average explains most of the spread.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
from _machine import cpu_model  # benchmarks/_machine.py


def main() -> None:
    from virdo_est.dataset.fem import ElasticModel, lame
    from virdo_est.dataset.mesh import MeshConfig
    from virdo_est.dataset.sdf import SdfConfig, sample_sdf
    from virdo_est.dataset.store import normalisation
    from virdo_est.dataset.tools import BUILTIN_TOOLS, Box, build_tool

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tools", default=",".join(BUILTIN_TOOLS))
    ap.add_argument("--size", type=float, default=MeshConfig().size_m, help="mesh size, metres")
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--no-baseline", action="store_true", help="skip the scikit-fem comparison")
    args = ap.parse_args()

    cpu = cpu_model()
    print(f"machine: {platform.node()} {cpu}, {os.cpu_count()} cores, load average {os.getloadavg()}")
    print(f"{'tool':<16}{'tets':>7}{'dofs':>8}{'mesh s':>8}{'asm s':>8}{'fact s':>8}{'solve ms':>10}{'sdf25k ms':>10}")
    baseline_done = args.no_baseline
    for name in args.tools.split(","):
        t0 = time.perf_counter()
        tool = build_tool(name, mesh=MeshConfig(size_m=args.size))
        t_mesh = time.perf_counter() - t0
        model = ElasticModel(tool)
        tm = model.timings_s
        hi = tool.tet_mesh.nodes.max(axis=0)
        box = Box((hi[0] - 0.01, -1.0, -1.0), (hi[0] + 1.0, 1.0, 1.0))
        ids = model.patch(box)
        solves = []
        for _ in range(args.repeat):
            s0 = time.perf_counter()
            model.solve_nodes(ids, [0.0, 0.0, 1.0])
            solves.append(time.perf_counter() - s0)
        surf = tool.surface_vertices_m
        center, scale = normalisation(surf)
        s0 = time.perf_counter()
        sample_sdf(
            surf, tool.surface_faces, center_m=center, scale_m=scale, rng=np.random.default_rng(0), config=SdfConfig()
        )
        t_sdf = time.perf_counter() - s0
        print(
            f"{name:<16}{tool.tet_mesh.tets.shape[0]:>7}{model.n_dofs:>8}{t_mesh:>8.2f}"
            f"{tm['setup'] + tm['assemble']:>8.2f}{tm['factorise']:>8.2f}"
            f"{1000 * statistics.median(solves):>10.1f}{1000 * t_sdf:>10.1f}"
        )
        if not baseline_done:
            from skfem import Basis, ElementTetP2, ElementVector, MeshTet, asm
            from skfem.models.elasticity import linear_elasticity

            s0 = time.perf_counter()
            mesh = MeshTet(tool.tet_mesh.nodes.T.copy(), tool.tet_mesh.tets.T.copy())
            basis = Basis(mesh, ElementVector(ElementTetP2()), intorder=2)
            asm(linear_elasticity(*lame(tool.material)), basis)
            t_ref = time.perf_counter() - s0
            ours = tm["setup"] + tm["assemble"]
            print(
                f"  baseline scikit-fem P2 setup+assembly {t_ref:.2f} s; ours {ours:.2f} s; ratio {t_ref / ours:.1f}x"
            )
            baseline_done = True


if __name__ == "__main__":
    main()
