"""ManiSkill3 environments for collection: an added hand camera, class labels by name, and the
bodies whose surface points are tracked."""
from __future__ import annotations

import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CAMERA_SIZE = 128


def load_task(task: str) -> dict:
    path = os.path.join(HERE, "tasks", f"{task}.json")
    if not os.path.exists(path):
        raise SystemExit(f"no task file {path} (map the task's text prompts to actors/links there)")
    with open(path) as f:
        return json.load(f)


def hand_camera_pose():
    """panda_v3.urdf's wrist RealSense (realsense_joint then camera_link_joint), relative to
    panda_hand; panda_v2 (the default robot) lacks that link, so the camera is mounted on the
    hand with the same offset."""
    import sapien
    from transforms3d.euler import euler2quat

    base = sapien.Pose(p=[0.035, 0.0, 0.036], q=euler2quat(0.0, -1.5707, 3.1415, "sxyz"))
    return base * sapien.Pose(p=[0.0, 0.02, 0.0115])


def register_with_hand_camera(task: str, size: int = CAMERA_SIZE) -> str:
    """Registers `<task>-samtm`: the task with a 128x128 external camera and a hand camera."""
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    uid = f"{task}-samtm"
    if uid in REGISTERED_ENVS:
        return uid
    base_cls = REGISTERED_ENVS[task].cls
    pose = hand_camera_pose()

    class WithHandCamera(base_cls):
        @property
        def _default_sensor_configs(self):
            cfgs = super()._default_sensor_configs
            cfgs = list(cfgs) if isinstance(cfgs, (list, tuple)) else [cfgs]
            if not any(c.uid == "hand_camera" for c in cfgs):
                cfgs.append(
                    CameraConfig(
                        "hand_camera", pose=pose, width=size, height=size, fov=np.pi / 2,
                        near=0.01, far=100, mount=self.agent.robot.links_map["panda_hand"],
                    )
                )
            return cfgs

    WithHandCamera.__name__ = f"{base_cls.__name__}WithHandCamera"
    register_env(uid, max_episode_steps=100_000)(WithHandCamera)
    return uid


def make_env(task: str, control_mode: str, render: bool):
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    if render:
        uid = register_with_hand_camera(task)
        return gym.make(
            uid, obs_mode="rgb+depth+segmentation", control_mode=control_mode,
            sim_backend="physx_cpu", render_backend="sapien_cpu", num_envs=1,
            sensor_configs=dict(width=CAMERA_SIZE, height=CAMERA_SIZE),
        )
    return gym.make(
        task, obs_mode="none", control_mode=control_mode, sim_backend="physx_cpu",
        render_backend="sapien_cpu", num_envs=1, max_episode_steps=100_000,
    )


def find_body(env, name: str):
    """An actor (by name) or a robot link (by name)."""
    u = env.unwrapped
    links = u.agent.robot.links_map
    if name in links:
        return links[name]
    actors = u.scene.actors
    if name in actors:
        return actors[name]
    raise SystemExit(f"{u.spec.id if u.spec else ''}: no actor or robot link named {name!r}")


def label_lut(env, task_cfg: dict) -> np.ndarray:
    """Per-scene segmentation id -> class label (0 = background)."""
    u = env.unwrapped
    ids = [int(k) for k in u.segmentation_id_map.keys()]
    lut = np.zeros(max(ids) + 2, np.uint8)
    for c in task_cfg["classes"]:
        for name in c.get("links", []) + c.get("actors", []):
            if name in u.agent.robot.links_map or name in u.scene.actors:
                lut[int(find_body(env, name).per_scene_id[0])] = c["label"]
    return lut


def body_mesh(body):
    """The body's surface in its own frame (actors: first collision mesh; links: render shapes)."""
    from mani_skill.utils.geometry.trimesh_utils import get_render_shape_meshes, merge_meshes
    from mani_skill.utils.structs.actor import Actor

    if isinstance(body, Actor):
        mesh = body.get_first_collision_mesh(to_world_frame=False)
        if mesh is not None:
            return mesh
    meshes = []
    for shape in body.render_shapes[0]:
        meshes += get_render_shape_meshes(shape)
    return merge_meshes(meshes)


class TrackedPoints:
    """>= n surface points per tracked body, fixed in each body's frame; and, for the views of
    moving cameras, points on the background's upward surfaces (class 0; the task file's
    "background" entry), so that a background query there follows the camera's motion instead
    of standing still (the dataset's ground-truth rule, docs/dataset.md)."""

    def __init__(self, env, task_cfg: dict, per_body: int, seed: int):
        import trimesh

        self.bodies, self.local, classes, self.info = [], [], [], []
        for c in task_cfg["classes"]:
            for name in c.get("track", []):
                body = find_body(env, name)
                mesh = body_mesh(body)
                if mesh is None:
                    raise SystemExit(f"tracked body {name!r} has no mesh")
                pts, _ = trimesh.sample.sample_surface(mesh, per_body, seed=seed + len(self.bodies))
                self.bodies.append(body)
                self.local.append(np.asarray(pts, np.float64))
                classes.append(np.full(per_body, c["label"], np.uint8))
                self.info.append({"body": name, "label": c["label"], "points": per_body})
        objects = sum(len(p) for p in self.local)
        bg = task_cfg.get("background")
        for name in (bg or {}).get("track", []):
            body = find_body(env, name)
            pts = background_points(body, bg["points"], bg["xy_range"], seed + len(self.bodies))
            self.bodies.append(body)
            self.local.append(pts)
            classes.append(np.zeros(len(pts), np.uint8))
            self.info.append({"body": name, "label": 0, "points": len(pts), "views": list(MOVING_ROLES),
                              "xy_range": bg["xy_range"]})
        self.classes = np.concatenate(classes)
        self.is_object = np.arange(len(self.classes)) < objects

    def view_mask(self, role: str) -> np.ndarray:
        """Which points a view of `role` tracks: the objects, and the background for a moving
        camera (a fixed camera's background stands still, the dataset's default)."""
        return np.ones_like(self.is_object) if role in MOVING_ROLES else self.is_object

    def world(self) -> np.ndarray:
        """(P, 3) world positions now."""
        out = []
        for body, local in zip(self.bodies, self.local):
            m = body.pose.to_transformation_matrix()[0].cpu().numpy().astype(np.float64)
            out.append(local @ m[:3, :3].T + m[:3, 3])
        return np.concatenate(out)


MOVING_ROLES = ("wrist",)


def background_points(body, n: int, xy_range, seed: int) -> np.ndarray:
    """`n` points on the upward-facing surfaces of a static `body` (the table's top) whose world
    x, y lie in `xy_range` ([[x0, x1], [y0, y1]]: the workspace a wrist camera sees), in the
    body's frame."""
    import trimesh

    mesh = body_mesh(body)
    if mesh is None:
        raise SystemExit("background body has no mesh")
    m = body.pose.to_transformation_matrix()[0].cpu().numpy().astype(np.float64)
    (x0, x1), (y0, y1) = xy_range
    kept, tries = [], 0
    while sum(len(k) for k in kept) < n and tries < 20:
        pts, faces = trimesh.sample.sample_surface(mesh, 20 * n, seed=seed + tries)
        world = pts @ m[:3, :3].T + m[:3, 3]
        up = (mesh.face_normals[faces] @ m[:3, :3].T)[:, 2] > 0.9
        inside = (world[:, 0] >= x0) & (world[:, 0] <= x1) & (world[:, 1] >= y0) & (world[:, 1] <= y1)
        kept.append(np.asarray(pts, np.float64)[up & inside])
        tries += 1
    pts = np.concatenate(kept)[:n]
    if len(pts) < n:
        raise SystemExit(f"background: only {len(pts)} of {n} points on upward faces in {xy_range}")
    return pts


def project(world: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray, depth_m: np.ndarray,
            tol: float = 0.01):
    """Normalised (x/W, y/H) image points and z-buffer visibility of world points.

    OpenCV convention (extrinsic: world -> camera, z forward); pixel (col, row) covers
    [col, col+1) x [row, row+1), so x = u / W. Visible: in front of the camera, inside the image,
    and the rendered depth at that pixel is within `tol` metres of the point's depth (so the
    segmentation stays an independent check of the geometry)."""
    h, w = depth_m.shape
    cam = world @ extrinsic[:, :3].T + extrinsic[:, 3]
    z = cam[:, 2]
    front = z > 1e-4
    zs = np.where(front, z, 1.0)
    uv = (cam @ intrinsic.T)[:, :2] / zs[:, None]
    uv = np.where(front[:, None], uv, -1.0)
    uv = np.clip(uv, -4.0 * max(w, h), 5.0 * max(w, h))
    col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    d = depth_m[np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)]
    visible = inside & (np.abs(d - z) < tol)
    pts = np.stack([uv[:, 0] / w, uv[:, 1] / h], axis=1).astype(np.float32)
    return pts, visible.astype(np.uint8)
