"""A Rerun recording of each run (``recording.rrd``) and ``recon view`` (issue 15, items 4-5).

Needs the ``viz`` extra (``pip install "recon-trajopt[viz]"``, the ``rerun-sdk`` package).
Turned on by ``[viz] record = true`` or ``recon run --record``. The pipeline's driver calls
:meth:`RunRecorder.after_stage` with the run state after every finished stage; the recorder
only reads the state (it never changes what the stages compute).

Entity paths (metres; ``world`` is the robot base frame, ``ycb`` the ground-truth mesh frame)::

    world/table                       the believed table top (static)
    world/first_view                  the first frame's points, robot pixels removed (static)
    world/object_points               the segmented object S_t (static)
    world/gpis/surface                GPIS surface S_e coloured by predictive variance (static)
    world/plan/candidates/<i>         the N_o seed gripper paths (static)
    world/plan/elites/<i>             each CEM iteration's elite gripper paths, when the
                                      planner keeps them (timeline ``cem_iteration``)
    world/plan/chosen                 the chosen gripper path (static)
    world/plan/planned_visible        the GPIS points it was planned to see (static)
    world/camera                      camera pose + pinhole, with depth and rgb images
    world/gripper                     believed gripper pose and mesh
    world/robot/<i>, .../mesh         the robot's visual shapes at the believed joint angles,
                                      when the robot backend offers them (``visual_shapes``)
    world/object_estimated            the object pose the pipeline estimated (tracked, or the
                                      believed gripper pose with fusion.pose_source=kinematics)
    world/object_estimated/model      the fused model so far, in the object frame
    world/object_true                 true object pose (evaluation data) with its mesh
    world/executed_path               the gripper path executed so far
    plan/entropy, plan/mean_cost      per CEM iteration (timeline ``cem_iteration``)
    tracking/error_mm                 ADD between estimated and true object pose, per frame
    ycb/ground_truth, ycb/reconstruction (coloured by distance to the ground truth, mm),
    ycb/reconstruction_closed, ycb/gpis_surface, ycb/fused_points    final results (static)

Timelines: ``frame`` (index of the camera frame, the capture order) and ``cem_iteration``.
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["RECORDING_FILE", "RunRecorder", "VizSettings", "import_rerun", "open_recorder", "view",
           "view_command"]

#: The recording's file name inside a run folder.
RECORDING_FILE = "recording.rrd"

_INSTALL = 'the Rerun recording needs the viz extra: pip install "recon-trajopt[viz]"'


@dataclass(frozen=True)
class VizSettings:
    """Rerun recording of runs (config section ``[viz]``).

    Attributes
    ----------
    record : bool, write ``recording.rrd`` into every run folder
    """

    record: bool = False


def import_rerun() -> Any:
    """The ``rerun`` module, or RuntimeError saying how to install it."""
    try:
        import rerun
    except ImportError as exc:
        raise RuntimeError(_INSTALL) from exc
    return rerun


def _colormap(values: np.ndarray) -> np.ndarray:
    """(n,) values -> (n, 3) uint8 colours, blue (low) to red (high), by rank-free scaling."""
    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    lo, hi = (np.min(v[finite]), np.max(v[finite])) if finite.any() else (0.0, 1.0)
    t = np.clip((np.where(finite, v, hi) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return (np.stack([t, 1.0 - np.abs(2.0 * t - 1.0), 1.0 - t], axis=1) * 255).astype(np.uint8)


def _gripper_path(kin: Any, trajectory: np.ndarray) -> np.ndarray | None:
    """(m, 3) gripper positions along a joint trajectory, or None without kinematics."""
    try:
        return np.array([np.asarray(kin.gripper_pose(q))[:3, 3] for q in np.atleast_2d(
            trajectory)])
    except (NotImplementedError, ValueError, AttributeError):
        return None


class RunRecorder:
    """Writes one run's recording as the pipeline's stages finish.

    Parameters
    ----------
    path : str or Path, the ``.rrd`` file to write
    recording_id : str, identifies the recording (e.g. the run id)
    """

    def __init__(self, path: str | Path, recording_id: str = "recon-run") -> None:
        self.rr = import_rerun()
        self.path = Path(path)
        self.rec = self.rr.RecordingStream("recon", recording_id=recording_id)
        self.rec.save(str(self.path))
        self.rec.log("world", self.rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._handlers: dict[str, Callable[[Any], None]] = {
            "first_view": self._first_view, "segmentation": self._segmentation,
            "gpis": self._gpis, "transition_plan": self._plan, "fusion": self._frames,
            "artifacts": self._results,
        }

    def after_stage(self, stage: str, run: Any) -> None:
        """Log what ``stage`` added to ``run`` (a :class:`recon.pipeline.RunState`)."""
        handler = self._handlers.get(stage)
        if handler is not None:
            handler(run)

    def close(self) -> None:
        """Flush and close the file."""
        self.rec.flush()
        self.rec.disconnect()

    # --------------------------------------------------------------------- stages
    def _mesh(self, entity: str, mesh: Any, colors: np.ndarray | None = None) -> None:
        self.rec.log(entity, self.rr.Mesh3D(
            vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
            triangle_indices=np.asarray(mesh.faces, dtype=np.uint32),
            vertex_colors=colors), static=True)

    def _first_view(self, run: Any) -> None:
        points = run.data["points0_in_world"]
        self.rec.log("world/first_view", self.rr.Points3D(points, radii=0.002), static=True)
        top_z = float(run.workspace.table.top_z)
        centre = np.median(points, axis=0)
        self.rec.log("world/table", self.rr.Boxes3D(
            centers=[[centre[0], centre[1], top_z - 0.005]], half_sizes=[[0.6, 0.6, 0.005]],
            colors=[[140, 110, 80]]), static=True)

    def _segmentation(self, run: Any) -> None:
        self.rec.log("world/object_points", self.rr.Points3D(
            run.data["object_points_in_world"], radii=0.002, colors=[[255, 200, 0]]),
            static=True)

    def _gpis(self, run: Any) -> None:
        surface = run.data["surface_in_object"]
        if len(surface.vertices) == 0:
            return
        _, var = run.data["gpis"].predict(np.asarray(surface.vertices))
        self._mesh("world/gpis/surface", surface, _colormap(var))

    def _path(self, entity: str, kin: Any, trajectory: Any, color: list[int]) -> bool:
        path = _gripper_path(kin, np.asarray(trajectory))
        if path is None or len(path) < 2:
            return False
        self.rec.log(entity, self.rr.LineStrips3D([path], colors=[color]), static=True)
        return True

    def _plan(self, run: Any) -> None:
        plan, kin = run.data["plan"], run.robot.kinematics
        seeds = np.asarray(plan.extras.get("seed_trajectories", np.zeros((0, 0))))
        n_joints = len(kin.joint_names)
        for i, flat in enumerate(seeds):
            self._path(f"world/plan/candidates/{i}", kin, np.reshape(flat, (-1, n_joints)),
                       [120, 120, 255])
        self._path("world/plan/chosen", kin, plan.trajectory, [0, 220, 0])
        visible = np.asarray(plan.visible_indices, dtype=np.int64)
        vertices = np.asarray(run.data["surface_in_object"].vertices)
        if len(visible) and len(vertices):
            self.rec.log("world/plan/planned_visible", self.rr.Points3D(
                vertices[visible[visible < len(vertices)]], radii=0.003,
                colors=[[0, 255, 0]]), static=True)
        for entry in plan.history:
            self.rec.set_time("cem_iteration", sequence=int(entry["iteration"]))
            if entry.get("best") is not None and np.isfinite(entry["best"]):
                self.rec.log("plan/entropy", self.rr.Scalars(-float(entry["best"])))
            if entry.get("mean") is not None and np.isfinite(entry["mean"]):
                self.rec.log("plan/mean_cost", self.rr.Scalars(float(entry["mean"])))
            for j, flat in enumerate(entry.get("elites", ())):
                path = _gripper_path(kin, np.reshape(flat, (-1, n_joints)))
                if path is not None:
                    self.rec.log(f"world/plan/elites/{j}", self.rr.LineStrips3D([path]))
        self.rec.reset_time()

    def _camera(self, frame: Any) -> None:
        intr, rr = frame.intrinsics, self.rr
        pose = np.asarray(frame.world_from_camera)
        self.rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3],
                                                    mat3x3=pose[:3, :3]))
        self.rec.log("world/camera", rr.Pinhole(
            focal_length=[intr.fx, intr.fy], principal_point=[intr.cx, intr.cy],
            width=intr.width, height=intr.height))
        depth = np.asarray(frame.depth, dtype=np.float32)
        self.rec.log("world/camera/depth", rr.DepthImage(
            np.where(np.isfinite(depth), depth, 0.0).astype(np.float32), meter=1.0))
        if frame.rgb is not None:  # frames captured without colour have none
            self.rec.log("world/camera/rgb", rr.Image(np.asarray(frame.rgb, dtype=np.uint8)))

    def _frames(self, run: Any) -> None:
        """Every camera frame on the ``frame`` timeline: camera, gripper, model, truth."""
        rr, d = self.rr, run.data
        frames = [d["frame_lifted"], *d["frames"][1:]]
        clouds = d["in_hand_clouds"][:len(frames)]  # (the first view, if used, comes last)
        self._mesh("world/gripper/mesh", run.robot.kinematics.gripper_mesh())
        shapes: list[tuple[str, Any]] = getattr(run.robot, "visual_shapes", list)()
        for i, (_, shape) in enumerate(shapes):
            self._mesh(f"world/robot/{i}/mesh", shape)
        truth_mesh = run.truth.ground_truth_mesh()
        self._mesh("world/object_true/mesh", truth_mesh)
        vertices = np.asarray(truth_mesh.vertices)
        lifted = d["frame_lifted"]
        gripper_from_ycb = np.linalg.inv(np.asarray(lifted.world_from_gripper)) @ np.asarray(
            run.truth.world_from_ycb[lifted.index])
        self.rec.set_time("frame", sequence=int(d["frame0"].index))
        self._camera(d["frame0"])
        path: list[np.ndarray] = []
        model: list[np.ndarray] = []
        # the estimated object pose per in-hand frame (tracked), else the gripper's
        estimated = d.get("world_from_object_per_frame",
                          [np.asarray(f.world_from_gripper) for f in frames])
        for frame, cloud, world_from_object in zip(frames, clouds, estimated, strict=False):
            self.rec.set_time("frame", sequence=int(frame.index))
            self._camera(frame)
            if shapes:
                for i, pose in enumerate(run.robot.visual_poses(np.asarray(frame.q))):
                    self.rec.log(f"world/robot/{i}", rr.Transform3D(
                        translation=pose[:3, 3], mat3x3=pose[:3, :3]))
            world_from_gripper = np.asarray(frame.world_from_gripper)
            self.rec.log("world/gripper", rr.Transform3D(
                translation=world_from_gripper[:3, 3], mat3x3=world_from_gripper[:3, :3]))
            world_from_object = np.asarray(world_from_object)
            self.rec.log("world/object_estimated", rr.Transform3D(
                translation=world_from_object[:3, 3], mat3x3=world_from_object[:3, :3]))
            model.append(np.asarray(cloud))
            self.rec.log("world/object_estimated/model", rr.Points3D(np.concatenate(model),
                                                                     radii=0.0015))
            path.append(world_from_gripper[:3, 3])
            if len(path) > 1:
                self.rec.log("world/executed_path", rr.LineStrips3D([np.array(path)],
                                                                    colors=[[255, 80, 0]]))
            true_pose = np.asarray(run.truth.world_from_ycb[frame.index])
            self.rec.log("world/object_true", rr.Transform3D(
                translation=true_pose[:3, 3], mat3x3=true_pose[:3, :3]))
            believed = world_from_object @ gripper_from_ycb
            error = np.linalg.norm((vertices @ believed[:3, :3].T + believed[:3, 3])
                                   - (vertices @ true_pose[:3, :3].T + true_pose[:3, 3]),
                                   axis=1).mean()
            self.rec.log("tracking/error_mm", rr.Scalars(1000.0 * float(error)))
        self.rec.reset_time()

    def _results(self, run: Any) -> None:
        """The final meshes in the ycb frame; the reconstruction coloured by its error."""
        import trimesh
        from scipy.spatial import cKDTree

        d = run.data
        truth = run.truth.ground_truth_mesh()
        self._mesh("ycb/ground_truth", truth)
        dense = trimesh.sample.sample_surface(truth, 100_000, seed=0)[0]
        mesh = d["mesh_in_ycb"]
        error_mm = 1000.0 * cKDTree(dense).query(np.asarray(mesh.vertices))[0]
        self._mesh("ycb/reconstruction", mesh, _colormap(np.minimum(error_mm, 10.0)))
        self._mesh("ycb/reconstruction_closed", d["closed_in_ycb"])
        self._mesh("ycb/gpis_surface", d["gpis_in_ycb"])
        fused = d["fused"]
        ycb_from_gripper = d["ycb_from_gripper"]
        points = fused.points_in_object @ ycb_from_gripper[:3, :3].T + ycb_from_gripper[:3, 3]
        self.rec.log("ycb/fused_points", self.rr.Points3D(points, radii=0.001), static=True)


def open_recorder(config: Any, out_dir: Path, recording_id: str) -> RunRecorder | None:
    """A recorder for the run in ``out_dir`` when ``config.viz.record`` is on, else None."""
    if not config.viz.record:
        return None
    return RunRecorder(Path(out_dir) / RECORDING_FILE, recording_id)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def view_command(run_dir: str | Path, web: bool = False, web_port: int = 0,
                 bind: str = "127.0.0.1") -> list[str]:
    """The ``rerun`` command line that shows the recording of ``run_dir``.

    Raises
    ------
    RuntimeError
        Without the viz extra.
    FileNotFoundError
        When ``run_dir`` holds no recording (the message says how to make one).
    """
    path = Path(run_dir)
    recording = path / RECORDING_FILE if path.is_dir() else path
    if not recording.is_file():
        raise FileNotFoundError(
            f"no {RECORDING_FILE} in {str(path)!r}; record a run with `recon run --record ...`"
            " or set `[viz] record = true` (--set viz.record=true) for a sweep")
    import_rerun()
    import rerun_cli

    command = [str(Path(rerun_cli.__file__).parent / "rerun"), str(recording)]
    if web:
        command += ["--web-viewer", "--bind", bind, "--web-viewer-port",
                    str(web_port or _free_port()), "--port", str(_free_port())]
    return command


def view(run_dir: str | Path, web: bool = False, web_port: int = 0,
         bind: str = "127.0.0.1") -> int:
    """Open the Rerun viewer on a run's recording (``recon view``); does not return.

    The process becomes the Rerun viewer (``exec``), so Ctrl-C and signals reach it directly.
    ``web`` serves the web viewer on ``bind`` (default 127.0.0.1, this machine only) and
    ``web_port`` (0: a free port) until interrupted.
    """
    command = view_command(run_dir, web, web_port, bind)
    if web:
        port = command[command.index("--web-viewer-port") + 1]
        print(f"serving the Rerun web viewer on http://{bind}:{port} (Ctrl-C stops it)",
              flush=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(command[0], command)
    return 1  # pragma: no cover - execv does not return
