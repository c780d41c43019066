"""Grasp every paper object at several seeds (issue 12) and print the success table.

    PYTHONPATH=python nice -n 5 python examples/grasp_sweep.py [--seeds 5] [--objects A B ...]
        [--json out.json]

Each trial runs the pipeline's stages "scene" ... "grasp" (python/recon/pipeline.py) with the
default configuration: one noisy RGB-D view, table RANSAC + clusters, the GPIS fit on the
1 cm voxel-downsampled object points, its 5 mm surface and PCA centroid pose, Algorithm 1
(``recon.planning.plan_grasp``) and ``Workcell.execute_grasp`` with a 10 cm lift. A trial
succeeds when the simulated grasp lifted the object at least 5 cm. The table lists per
object the successes over the seeds, the median grasp planning time and the candidate kinds
that won; failures print their reasons.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def grasp_trial(object_name: str, seed: int, execute: bool = True,
                **workcell_kwargs: Any) -> dict[str, Any]:
    """One grasp as the pipeline runs it: view, segment, GPIS, Algorithm 1, grasp and lift.

    Parameters
    ----------
    object_name : str
        YCB object name.
    seed : int
        Scene seed (object pose, depth noise) and segmentation seed.
    execute : bool
        Also execute the planned grasp in the simulator (else only plan).
    **workcell_kwargs
        Extra keyword arguments for ``recon.sim.Workcell`` (e.g. a world preset).

    Returns
    -------
    dict
        ``plan`` (GraspPlan), ``plan_s`` and ``plan_cpu_s`` (planning wall and CPU time of
        this process, s), ``grasp`` (GraspResult or
        None), ``success`` (lifted >= 5 cm), ``reason``, ``lift_m``, ``wc`` (closed), ``cloud``,
        ``surface``, ``world_from_object_est``, ``q0`` and ``table`` (the planning inputs).
    """
    from recon.gpis import GPIS
    from recon.perception import PerceptionSettings, segment_object
    from recon.planning import GraspSettings, plan_grasp
    from recon.sim import Workcell
    from recon.spatial import backproject, transform_points, voxel_downsample

    with Workcell(object_name=object_name, seed=int(seed), depth_noise=True,
                  **workcell_kwargs) as wc:
        frame0 = wc.capture()
        points0 = transform_points(np.asarray(frame0.world_from_camera),
                                   backproject(frame0.depth, frame0.intrinsics,
                                               ~_dilate(frame0.robot_mask, 2)))
        seg = segment_object(points0, PerceptionSettings(), seed=int(seed))
        cloud = np.asarray(seg.object_points, dtype=np.float64)
        gp = GPIS(kernel="se", length_scale=0.1, variance=2.0, noise=0.1)
        gp.fit(voxel_downsample(cloud, 0.01)[0])
        surface = gp.surface(resolution=0.005)
        pose = np.asarray(gp.centroid_pose(), dtype=np.float64)
        start, start_cpu = time.perf_counter(), time.process_time()
        plan = plan_grasp(wc.kin, pose, cloud, np.asarray(frame0.q, dtype=np.float64),
                          wc.table, GraspSettings(p_g=0.5, n_waypoints=8), surface=surface)
        plan_s, plan_cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
        out = {"plan": plan, "plan_s": plan_s, "plan_cpu_s": plan_cpu_s, "grasp": None,
               "success": False, "reason": plan.reason, "lift_m": 0.0, "wc": wc, "cloud": cloud,
               "surface": surface, "world_from_object_est": pose,
               "q0": np.asarray(frame0.q, dtype=np.float64), "table": wc.table}
        if plan.success and execute:
            grasp = wc.execute_grasp(plan.trajectory, lift_height=0.1)
            out.update(grasp=grasp, success=bool(grasp.success), lift_m=float(grasp.lift_m),
                       reason="" if grasp.success else f"execution: {grasp.reason}")
        elif not plan.success:
            out["reason"] = f"planning: {plan.reason}"
    return out


def _dilate(mask: np.ndarray, iterations: int) -> np.ndarray:
    from scipy.ndimage import binary_dilation

    m = np.asarray(mask, dtype=bool)
    return binary_dilation(m, iterations=iterations) if m.any() else m


def _kind(plan: Any) -> str:
    """Which candidate won: ``axis<f>`` or ``antipodal``, and the approach (top/side/...)."""
    won = [a for a in plan.attempts if a.get("success") and a.get("cost") == plan.cost]
    return str(won[0].get("candidate", f"axis{plan.axis_free}")) if won else "-"


def main() -> None:
    from recon.sim.assets import PAPER_OBJECTS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--objects", nargs="*", default=list(PAPER_OBJECTS))
    parser.add_argument("--json", default=None, help="write the per-trial rows here")
    args = parser.parse_args()
    rows = []
    for name in args.objects:
        for seed in range(args.seeds):
            t = grasp_trial(name, seed)
            row = {"object": name, "seed": seed, "success": t["success"],
                   "plan_s": t["plan_s"], "plan_cpu_s": t["plan_cpu_s"],
                   "lift_m": t["lift_m"], "reason": t["reason"],
                   "winner": _kind(t["plan"]), "n_attempts": len(t["plan"].attempts)}
            rows.append(row)
            print(f"{name:24s} seed {seed}: {'ok ' if row['success'] else 'FAIL'} "
                  f"plan {row['plan_s']:5.2f} s (cpu {row['plan_cpu_s']:5.2f} s) "
                  f"lift {row['lift_m'] * 100:4.1f} cm "
                  f"{row['winner']} {row['reason'][:160]}", flush=True)
    print(f"\n{'object':24s} success  median plan s (cpu)  winners   "
          f"(load: {os.getloadavg()})")
    for name in args.objects:
        rs = [r for r in rows if r["object"] == name]
        wins = sorted({r["winner"] for r in rs if r["success"]})
        print(f"{name:24s} {sum(r['success'] for r in rs)}/{len(rs)}      "
              f"{np.median([r['plan_s'] for r in rs]):6.2f} "
              f"({np.median([r['plan_cpu_s'] for r in rs]):5.2f})   {', '.join(wins)}")
    print(f"total: {sum(r['success'] for r in rows)}/{len(rows)}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
