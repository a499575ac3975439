"""Back-projection and the robosuite/MuJoCo camera conventions, against known geometry."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from aegis_gym.envs.scene import CameraFrame
from aegis_gym.perception import (
    back_project,
    depth_buffer_to_metres,
    flip_intrinsics_vertically,
    frame_points,
    fuse_clouds,
    intrinsics_from_fovy,
    masked_cloud,
    mujoco_camera_to_world,
    opengl_to_upright,
    robosuite_camera_frame,
    segmentation_to_geom_ids,
)
from perception_fakes import Box, Sphere, look_at, pinhole, render

SHAPE = (60, 80)
K = pinhole(70.0, *SHAPE)


def test_plane_points_land_on_the_plane_at_the_right_place():
    # camera 1 m above the table looking straight down: every pixel hits z = 0
    cam_to_world = look_at([0.2, -0.1, 1.0], [0.2, -0.1, 0.0], up=(0.0, 1.0, 0.0))
    depth, _ = render({}, K, cam_to_world, SHAPE)
    points = back_project(depth, K, cam_to_world)
    assert points.shape == (SHAPE[0] * SHAPE[1], 3)
    np.testing.assert_allclose(points[:, 2], 0.0, atol=1e-12)
    # the principal point ((W-1)/2, (H-1)/2) sits between four pixels; their mean is the foot point
    centre = points.reshape(*SHAPE, 3)[29:31, 39:41].reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(centre, [0.2, -0.1, 0.0], atol=1e-12)
    # one pixel step at 1 m is 1/f metres
    grid = points.reshape(*SHAPE, 3)
    assert np.linalg.norm(grid[0, 1] - grid[0, 0]) == pytest.approx(1.0 / 70.0, rel=1e-9)


def test_sphere_points_lie_on_the_sphere_and_face_the_camera():
    sphere = Sphere(np.array([0.1, 0.05, 0.3]), 0.08)
    cam_to_world = look_at([0.9, -0.3, 0.8], sphere.center)
    depth, seg = render({3: sphere}, K, cam_to_world, SHAPE)
    points = back_project(depth, K, cam_to_world, seg == 3)
    assert len(points) == int((seg == 3).sum()) > 80
    np.testing.assert_allclose(np.linalg.norm(points - sphere.center, axis=1), 0.08, atol=1e-9)
    eye = cam_to_world[:3, 3]
    assert np.all((points - sphere.center) @ (eye - sphere.center) > 0.0)  # only the visible hemisphere


def test_invalid_depth_and_mask_are_skipped():
    depth = np.array([[1.0, np.nan], [np.inf, 0.0]])
    assert back_project(depth, np.eye(3), np.eye(4)).tolist() == [[0.0, 0.0, 1.0]]
    mask = np.array([[False, True], [True, True]])
    assert back_project(depth, np.eye(3), np.eye(4), mask).shape == (0, 3)


def test_back_project_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"depth must have shape \(H, W\), got \(2, 2, 1\)"):
        back_project(np.ones((2, 2, 1)), np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match=r"intrinsics must have shape \(3, 3\), got \(2, 3\)"):
        back_project(np.ones((2, 2)), np.eye(3)[:2], np.eye(4))
    with pytest.raises(ValueError, match=r"cam_to_world must have shape \(4, 4\), got \(3, 4\)"):
        back_project(np.ones((2, 2)), np.eye(3), np.eye(4)[:3])
    with pytest.raises(ValueError, match=r"mask must have the depth's shape \(2, 2\), got \(1, 2\)"):
        back_project(np.ones((2, 2)), np.eye(3), np.eye(4), np.ones((1, 2), bool))


def test_fusing_two_views_of_a_box_covers_both_sides():
    box = Box(np.array([-0.05, -0.03, 0.0]), np.array([0.05, 0.03, 0.12]))
    clouds = []
    for eye in ([0.6, 0.0, 0.4], [-0.6, 0.0, 0.4]):
        cam_to_world = look_at(eye, box.center)
        depth, seg = render({7: box}, K, cam_to_world, SHAPE)
        clouds.append(frame_points(CameraFrame("cam", depth, K, cam_to_world, segmentation=seg), seg == 7))
    fused = fuse_clouds(clouds)
    assert len(fused) == sum(map(len, clouds))
    np.testing.assert_allclose(fused.min(axis=0)[:2], [-0.05, -0.03], atol=0.01)
    np.testing.assert_allclose(fused.max(axis=0), [0.05, 0.03, 0.12], atol=0.01)
    assert fuse_clouds([]).shape == (0, 3)


# --- robosuite / MuJoCo conventions --------------------------------------------------------------


def test_opengl_flip_reverses_rows_only():
    raw = np.arange(12).reshape(3, 4)
    np.testing.assert_array_equal(opengl_to_upright(raw), raw[::-1])
    rgb = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    assert opengl_to_upright(rgb)[0, 0].tolist() == rgb[1, 0].tolist()
    with pytest.raises(ValueError, match="at least 2 dimensions"):
        opengl_to_upright(np.zeros(3))


def test_raw_image_with_flipped_intrinsics_gives_the_same_points():
    sphere = Sphere(np.array([0.0, 0.1, 0.2]), 0.05)
    cam_to_world = look_at([0.5, 0.4, 0.6], sphere.center)
    depth, seg = render({1: sphere}, K, cam_to_world, SHAPE)
    upright = back_project(depth, K, cam_to_world, seg == 1)
    raw_depth, raw_seg = depth[::-1], seg[::-1]
    raw = back_project(raw_depth, flip_intrinsics_vertically(K, SHAPE[0]), cam_to_world, raw_seg == 1)
    order = lambda p: p[np.lexsort(p.T)]  # noqa: E731 - row order differs, the set does not
    np.testing.assert_allclose(order(raw), order(upright), atol=1e-12)


def test_intrinsics_from_fovy_matches_the_frustum():
    K_fovy = intrinsics_from_fovy(45.0, 256, 320)
    # the top edge of the image (v = -0.5) is at fovy/2 above the axis
    assert (K_fovy[1, 2] + 0.5) / K_fovy[1, 1] == pytest.approx(np.tan(np.deg2rad(22.5)))
    assert K_fovy[0, 0] == K_fovy[1, 1]
    assert (K_fovy[0, 2], K_fovy[1, 2]) == (159.5, 127.5)
    with pytest.raises(ValueError, match=r"fovy_deg must lie in \(0, 180\), got 180.0"):
        intrinsics_from_fovy(180.0, 4, 4)


def test_depth_buffer_to_metres_inverts_the_projection():
    znear, zfar, extent = 0.01, 50.0, 2.5
    near, far = znear * extent, zfar * extent
    metres = np.array([[0.1, 0.5], [1.0, 3.0]])
    buffer = (1.0 - near / metres) / (1.0 - near / far)  # OpenGL's normalised depth of those distances
    np.testing.assert_allclose(depth_buffer_to_metres(buffer[..., None], znear, zfar, extent), metres, rtol=1e-12)
    with pytest.raises(ValueError, match=r"normalised values in \[0, 1\].*already in metres"):
        depth_buffer_to_metres(metres * 2, znear, zfar, extent)


def test_mujoco_camera_axes_become_opencv_axes():
    # a MuJoCo camera at (0, 0, 2) with identity orientation looks down (-z); +y of the image is up
    T = mujoco_camera_to_world([0.0, 0.0, 2.0], np.eye(3).ravel())
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1])  # optical axis
    np.testing.assert_allclose(T[:3, 1], [0, -1, 0])  # image "down" is MuJoCo's -y
    np.testing.assert_allclose(T[:3, 0], [1, 0, 0])
    point = T @ np.array([0.0, 0.0, 1.5, 1.0])
    np.testing.assert_allclose(point[:3], [0.0, 0.0, 0.5])


def test_segmentation_to_geom_ids_keeps_geoms_only():
    seg = np.array([[[5, 4], [3, 9]], [[-1, -1], [5, 0]]])  # (type, id): 5 = geom, 3 = site
    assert segmentation_to_geom_ids(seg).tolist() == [[4, -1], [-1, 0]]
    assert segmentation_to_geom_ids(np.array([[[2], [-1]]])).tolist() == [[2, -1]]
    with pytest.raises(ValueError, match=r"got \(2, 2, 3\)"):
        segmentation_to_geom_ids(np.zeros((2, 2, 3)))


def test_robosuite_camera_frame_from_a_fake_sim():
    height, width, fovy = 6, 8, 60.0
    xmat = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # MuJoCo camera looking along +y
    sim = SimpleNamespace(
        model=SimpleNamespace(
            camera_name2id={"agentview": 1}.__getitem__,
            cam_fovy=np.array([90.0, fovy]),
            stat=SimpleNamespace(extent=2.0),
            vis=SimpleNamespace(map=SimpleNamespace(znear=0.05, zfar=20.0)),
        ),
        data=SimpleNamespace(cam_xpos=np.array([[0, 0, 0], [0.1, -0.5, 1.0]]), cam_xmat=np.stack([np.eye(3).ravel(), xmat.ravel()])),
    )
    raw_depth = np.linspace(0.2, 0.9, height * width).reshape(height, width, 1)
    raw_rgb = np.arange(height * width * 3, dtype=np.uint8).reshape(height, width, 3)
    raw_seg = np.stack([np.full((height, width), 5), np.arange(height * width).reshape(height, width)], axis=-1)
    frame = robosuite_camera_frame(sim, "agentview", raw_depth, rgb=raw_rgb, segmentation=raw_seg)
    np.testing.assert_allclose(frame.depth, depth_buffer_to_metres(raw_depth, 0.05, 20.0, 2.0)[::-1])
    np.testing.assert_array_equal(frame.rgb, raw_rgb[::-1])
    np.testing.assert_array_equal(frame.segmentation, raw_seg[::-1, :, 1])
    np.testing.assert_allclose(frame.intrinsics, intrinsics_from_fovy(fovy, height, width))
    np.testing.assert_allclose(frame.cam_to_world[:3, 2], [0, 1, 0])  # looks along +y
    np.testing.assert_allclose(frame.cam_to_world[:3, 3], [0.1, -0.5, 1.0])


RENDER_SCRIPT = textwrap.dedent(
    """
    import json, sys, types
    import numpy as np
    sys.modules.setdefault("h5py", types.ModuleType("h5py"))  # camera_utils imports h5py, unused here
    from robosuite.utils import camera_utils as CU
    from robosuite.utils.binding_utils import MjRenderContextOffscreen, MjSim
    from aegis_gym.perception import back_project, robosuite_camera_frame

    xml = '''<mujoco><worldbody>
      <camera name="cam" pos="0.3 -0.2 1.5" xyaxes="0.96 0.28 0 -0.2 0.7 0.68" fovy="45"/>
      <geom name="ball" type="sphere" size="0.1" pos="0.35 0.25 0.5"/>
      <geom name="floor" type="plane" size="5 5 0.1"/>
    </worldbody></mujoco>'''
    sim = MjSim.from_xml_string(xml)
    sim.forward()
    MjRenderContextOffscreen(sim, device_id=-1)
    height, width = 120, 160
    rgb, depth = sim.render(camera_name="cam", height=height, width=width, depth=True)
    seg = sim.render(camera_name="cam", height=height, width=width, segmentation=True)
    frame = robosuite_camera_frame(sim, "cam", depth, rgb=rgb, segmentation=seg)
    ball = sim.model.geom_name2id("ball")
    from scipy.ndimage import binary_erosion
    inner = binary_erosion(frame.segmentation == ball, iterations=2)
    points = back_project(frame.depth, frame.intrinsics, frame.cam_to_world, inner)
    radius = np.linalg.norm(points - np.array([0.35, 0.25, 0.5]), axis=1)
    robosuite_K = CU.get_camera_intrinsic_matrix(sim, "cam", height, width)
    print(json.dumps({
        "n": int(len(points)),
        "median_error": float(np.median(np.abs(radius - 0.1))),
        "max_error": float(np.abs(radius - 0.1).max()),
        # robosuite computes in float32: 5e-5 m apart at 3 m
        "depth_matches": bool(np.allclose(frame.depth, CU.get_real_depth_map(sim, depth)[::-1], atol=1e-4)),
        "extrinsic_matches": bool(np.allclose(frame.cam_to_world, CU.get_camera_extrinsic_matrix(sim, "cam"))),
        "principal_point_shift": (robosuite_K - frame.intrinsics)[:2, 2].tolist(),
        "focal_matches": bool(np.allclose(robosuite_K[[0, 1], [0, 1]], frame.intrinsics[[0, 1], [0, 1]])),
    }))
    """
)


def test_real_mujoco_render_back_projects_onto_the_sphere():
    """robosuite 1.4 MjSim + EGL: our conversion agrees with camera_utils and lands on the geometry."""
    pytest.importorskip("robosuite")
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    result = subprocess.run(
        [sys.executable, "-c", RENDER_SCRIPT],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
    )
    lines = [line for line in result.stdout.splitlines() if line.startswith("{")]
    if not lines:
        if "EGL" in result.stderr or "OpenGL" in result.stderr:
            pytest.skip(f"no EGL rendering here: {result.stderr.strip().splitlines()[-1]}")
        pytest.fail(f"render script failed:\n{result.stderr[-3000:]}")
    report = json.loads(lines[-1])
    assert report["depth_matches"] and report["extrinsic_matches"] and report["focal_matches"]
    assert report["principal_point_shift"] == [0.5, 0.5]  # robosuite's (W/2, H/2) vs pixel centres
    assert report["n"] > 300
    assert report["median_error"] < 1.5e-3
    assert report["max_error"] < 4e-3


def test_masked_cloud_fuses_one_mask_per_frame():
    frame = CameraFrame("cam", np.full((2, 2), 2.0), np.eye(3), np.eye(4))
    masks = [np.eye(2, dtype=bool), np.ones((2, 2), bool)]
    cloud = masked_cloud([frame, frame], masks)
    np.testing.assert_array_equal(cloud, np.vstack([frame_points(frame, masks[0]), frame_points(frame, masks[1])]))
    with pytest.raises(ValueError, match="need one mask per frame, got 2 frames and 1 masks"):
        masked_cloud([frame, frame], masks[:1])
    with pytest.raises(ValueError, match=r"every cloud must have shape \(n, 3\), got \(4,\)"):
        fuse_clouds([np.zeros(4)])
