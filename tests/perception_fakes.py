"""Analytic cameras, a tiny scene env and a fake chat server for the perception tests.

Depth is exact: rays through pixel centres are intersected with spheres, axis-aligned boxes and
the table plane z = 0, so back-projected points must land on those surfaces.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aegis_gym.envs.scene import CameraFrame

TABLE_ID = 0
BACKGROUND_DEPTH = np.inf


def pinhole(focal: float, height: int, width: int) -> np.ndarray:
    return np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV-convention camera-to-world transform of a camera at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    transform = np.eye(4)
    transform[:3, :3] = np.stack([right, down, forward], axis=1)
    transform[:3, 3] = eye
    return transform


@dataclass(frozen=True)
class Sphere:
    center: np.ndarray
    radius: float

    def intersect(self, origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
        offset = origin - self.center
        a = np.einsum("ij,ij->i", rays, rays)
        b = 2.0 * rays @ offset
        c = offset @ offset - self.radius**2
        disc = b * b - 4 * a * c
        t = (-b - np.sqrt(np.where(disc >= 0, disc, 0.0))) / (2 * a)
        return np.where((disc >= 0) & (t > 0), t, np.inf)

    def corners(self) -> np.ndarray:
        return _box_corners(self.center - self.radius, self.center + self.radius)


@dataclass(frozen=True)
class Box:
    low: np.ndarray
    high: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.low) + np.asarray(self.high)) / 2

    def intersect(self, origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (np.asarray(self.low) - origin) / rays
            t2 = (np.asarray(self.high) - origin) / rays
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)

    def corners(self) -> np.ndarray:
        return _box_corners(np.asarray(self.low), np.asarray(self.high))


def _box_corners(low: np.ndarray, high: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])


def render(
    shapes: dict[int, Sphere | Box],
    intrinsics: np.ndarray,
    cam_to_world: np.ndarray,
    shape: tuple[int, int],
    table: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (optical-axis metres, inf = nothing) and geom-id segmentation (-1 = nothing)."""
    height, width = shape
    v, u = np.mgrid[0:height, 0:width]
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1).astype(float)
    rays = (pixels @ np.linalg.inv(intrinsics).T) @ cam_to_world[:3, :3].T  # optical component 1: t = depth
    origin = cam_to_world[:3, 3]
    depth = np.full(len(rays), BACKGROUND_DEPTH)
    seg = np.full(len(rays), -1, dtype=np.int32)
    if table:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(rays[:, 2] < 0, -origin[2] / rays[:, 2], np.inf)
        depth, seg = np.where(t < depth, t, depth), np.where(t < depth, TABLE_ID, seg)
    for geom_id, body in shapes.items():
        t = body.intersect(origin, rays)
        hit = t < depth
        depth[hit], seg[hit] = t[hit], geom_id
    return depth.reshape(shape), seg.reshape(shape)


@dataclass
class FakeScene:
    """A SceneInterface: a red mug (sphere) on the table inside the workspace, a moka pot (box) parked."""

    size: int = 96
    obstacles: dict[str, tuple[int, Sphere | Box]] = field(
        default_factory=lambda: {
            "red_coffee_mug_obstacle_1": (1, Sphere(np.array([0.1, 0.0, 0.05]), 0.04)),
            "moka_pot_obstacle_1": (2, Box(np.array([1.9, 1.9, 0.0]), np.array([2.0, 2.0, 0.12]))),
        }
    )
    active: str = "red_coffee_mug_obstacle_1"
    ee_position: np.ndarray = field(default_factory=lambda: np.array([-0.2, 0.0, 0.3]))
    frames_rendered: int = 0

    cameras = {
        "agentview": look_at([0.45, 0.0, 0.3], [0.1, 0.0, 0.05]),
        "backview": look_at([-0.2, 0.25, 0.3], [0.1, 0.0, 0.05]),
    }

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.ee_position.copy(), np.array([1.0, 0.0, 0.0, 0.0])

    def obstacle_names(self) -> list[str]:
        return list(self.obstacles)

    def active_obstacle(self) -> dict[str, Any]:
        return {"name": self.active, "category": "red_coffee_mug_obstacle", "position": self.obstacles[self.active][1].center}

    def object_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {name: (body.center.copy(), np.array([0.0, 0.0, 0.0, 1.0])) for name, (_, body) in self.obstacles.items()}

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return self.object_poses()[name]

    def camera_frame(self, camera: str, *, rgb: bool = False, segmentation: bool = False) -> CameraFrame:
        if camera not in self.cameras:
            raise ValueError(f"unknown camera {camera!r}")
        self.frames_rendered += 1
        intrinsics = pinhole(1.2 * self.size, self.size, self.size)
        shapes = {geom_id: body for geom_id, body in self.obstacles.values()}
        depth, seg = render(shapes, intrinsics, self.cameras[camera], (self.size, self.size))
        image = np.where((seg == 1)[..., None], [200, 30, 30], [120, 120, 120]).astype(np.uint8) if rgb else None
        return CameraFrame(camera, depth, intrinsics, self.cameras[camera], image, seg if segmentation else None)

    def obstacle_mask(self, frame: CameraFrame, obstacle: str) -> np.ndarray:
        if frame.segmentation is None:
            raise ValueError("frame has no segmentation")
        return frame.segmentation == self.obstacles[obstacle][0]

    def obstacle_contacts(self) -> list[tuple[str, str]]:
        return []

    def obstacle_geom_corners(self, obstacle: str) -> np.ndarray:
        return self.obstacles[obstacle][1].corners()

    def workspace_bounds(self) -> np.ndarray:
        return np.array([[-0.3, 0.3], [-0.3, 0.3], [0.005, 0.5]])


class FakeSceneEnv(gym.Env):
    """Moves the end-effector by 1 cm per unit action; info echoes the received action."""

    metadata = {"render_modes": []}

    def __init__(self, instruction: str = "put the bowl on the plate", scene: FakeScene | None = None) -> None:
        self.scene = scene or FakeScene()
        self.instruction = instruction
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)
        self._steps = 0

    def _info(self, action: np.ndarray | None = None) -> dict[str, Any]:
        return {
            "suite": "spatial",
            "instruction": self.instruction,
            "step": self._steps,
            "obstacle": self.scene.active_obstacle(),
            "received_action": None if action is None else np.array(action),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._steps = 0
        self.scene.ee_position = np.array([-0.2, 0.0, 0.3])
        return self.scene.ee_position.copy(), self._info()

    def step(self, action):
        self._steps += 1
        self.scene.ee_position = self.scene.ee_position + 0.01 * np.asarray(action[:3], dtype=np.float64)
        return self.scene.ee_position.copy(), 0.0, False, False, self._info(action)


def chat_reply(content: str) -> dict:
    return {"choices": [{"index": 0, "message": {"role": "assistant", "content": content}}]}


class FakeChatServer:
    """A chat-completions server on 127.0.0.1 answering from a script of (status, body, delay_s)."""

    def __init__(self, script: list[tuple[int, object, float]]) -> None:
        self.script = list(script)
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's naming
                length = int(self.headers["Content-Length"])
                body = json.loads(self.rfile.read(length))
                server.requests.append({"path": self.path, "headers": dict(self.headers), "json": body})
                status, reply, delay = server.script.pop(0) if len(server.script) > 1 else server.script[0]
                time.sleep(delay)
                payload = reply.encode() if isinstance(reply, str) else json.dumps(reply).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout test)

            def log_message(self, *args) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self) -> FakeChatServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
