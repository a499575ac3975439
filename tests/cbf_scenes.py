"""Random whole-robot scenes for the CBF tests: frames, attached ellipsoids, nearby obstacles, finite differences."""

from __future__ import annotations

import numpy as np

from aegis_gym.cbf import EllipsoidCBF, ProtectedEllipsoid, barrier
from aegis_gym.geometry import Ellipsoid, axis_angle_to_matrix, contact_function, matrix_to_quat

RNG = np.random.default_rng(2024)
EPS = 1e-6


def random_rotation(scale: float = 1.0) -> np.ndarray:
    return axis_angle_to_matrix(RNG.normal(size=3) * scale)


def random_local(offset_scale: float = 0.15) -> Ellipsoid:
    """An ellipsoid in a frame's coordinates, off the origin and rotated (a link's or a held object's shape)."""
    return Ellipsoid(center=RNG.normal(size=3) * offset_scale, rotation=random_rotation(),
                     semi_axes=RNG.uniform(0.03, 0.09, 3))


def frame_pose() -> tuple[np.ndarray, np.ndarray]:
    return RNG.normal(size=3) * 0.1 + [0.0, 0.0, 1.0], random_rotation()


def moved_frame(position: np.ndarray, rotation: np.ndarray, twist: np.ndarray, time: float):
    """The frame after a rigid motion with world twist [v; ω] about its origin for ``time`` seconds."""
    return position + time * twist[:3], axis_angle_to_matrix(time * twist[3:]) @ rotation


def numerical_h_rate(local: Ellipsoid, position, rotation, twist, obstacle: Ellipsoid, z) -> float:
    """dh/dt of the attached ellipsoid under the frame twist, z fixed, by central differences."""
    values = []
    for sign in (1.0, -1.0):
        p, r = moved_frame(position, rotation, twist, sign * EPS)
        values.append(barrier(local.from_frame(p, matrix_to_quat(r)), obstacle, z).h)
    return (values[0] - values[1]) / (2 * EPS)


def near_obstacle(ellipsoid: Ellipsoid, low: float = 0.005, high: float = 0.06) -> Ellipsoid:
    """A random obstacle disjoint from ``ellipsoid`` and close to it."""
    while True:
        direction = RNG.normal(size=3)
        direction /= np.linalg.norm(direction)
        candidate = Ellipsoid(center=ellipsoid.center + direction * RNG.uniform(0.08, 0.25), rotation=random_rotation(),
                              semi_axes=RNG.uniform(0.03, 0.08, 3))
        contact = contact_function(ellipsoid, candidate)
        if contact > 1.0 and np.sqrt(contact) - 1.0 < high / 0.1 and np.sqrt(contact) - 1.0 > low / 0.1:
            return candidate


def z_rate(before: np.ndarray, after: np.ndarray, dt: float) -> np.ndarray:
    """ż with normalise(z + dt·ż) = after and ż ⟂ z."""
    return (after / (after @ before) - before) / dt


def random_bodies(count: int, *, frames: list | None = None) -> tuple[list[ProtectedEllipsoid], list]:
    """A gripper, a carried object and links (random twist maps and drift), each on its own frame."""
    bodies, poses = [], []
    cbf = EllipsoidCBF()
    for index in range(count):
        position, rotation = frames[index] if frames else frame_pose()
        if index == 0:
            body = cbf.gripper(position, matrix_to_quat(rotation))
        elif index == 1:
            body = ProtectedEllipsoid.attached("carried_object", random_local(), position, matrix_to_quat(rotation))
        else:
            body = ProtectedEllipsoid.attached(f"link{index + 2}", random_local(), position, matrix_to_quat(rotation),
                                               np.eye(6) * 0.6 + RNG.normal(scale=0.3, size=(6, 6)),
                                               RNG.normal(scale=0.05, size=6))
        bodies.append(body)
        poses.append((position, rotation))
    return bodies, poses


def overlapping_scene(bodies_count: int, obstacle_count: int) -> tuple[list[ProtectedEllipsoid], list[Ellipsoid]]:
    """Bodies with weak random twist maps and large drift, obstacles anywhere near them (overlaps allowed):
    rows that often cannot all hold inside the action box."""
    bodies = []
    for index in range(bodies_count):
        ellipsoid = Ellipsoid(center=RNG.normal(size=3) * 0.1, rotation=random_rotation(),
                              semi_axes=RNG.uniform(0.03, 0.1, 3))
        twist_map = RNG.normal(size=(6, 6)) * 0.1 if RNG.random() < 0.7 else None
        drift = RNG.normal(size=6) * 0.3 if RNG.random() < 0.5 else None
        bodies.append(ProtectedEllipsoid(f"body{index}", ellipsoid, RNG.normal(size=3) * 0.1, twist_map, drift))
    obstacles = [Ellipsoid(center=bodies[RNG.integers(bodies_count)].ellipsoid.center + RNG.normal(size=3) * 0.09,
                           rotation=random_rotation(), semi_axes=RNG.uniform(0.03, 0.1, 3))
                 for _ in range(obstacle_count)]
    return bodies, obstacles


def model_twist(cbf: EllipsoidCBF, action: np.ndarray) -> np.ndarray:
    """The commanded EE twist of the filter's model: [action[0:3] m/s, rotation_rate·action[3:6] rad/s]."""
    return np.concatenate([action[:3], cbf.rotation_rate * np.asarray(action[3:6])])


def pair_values(bodies: list[ProtectedEllipsoid], obstacles: list[Ellipsoid], zs: np.ndarray) -> list:
    """Per (body, obstacle) pair, in the filter's row order: (barrier with pivot = the body frame's origin, z, body)."""
    return [(barrier(body.ellipsoid, obstacle, zs[k, j], pivot=body.ellipsoid.center - body.lever), zs[k, j], body)
            for k, body in enumerate(bodies) for j, obstacle in enumerate(obstacles)]


def row_residuals(cbf: EllipsoidCBF, action: np.ndarray, values: list, zs_after: np.ndarray) -> np.ndarray:
    """ḣ + α(h − margin) of every row in the filter's model at ``action``: g·(T·action + d) + μ·ż + α(h − margin)."""
    residuals = []
    for (value, z, body), z_after in zip(values, zs_after.reshape(-1, 3)):
        commanded = model_twist(cbf, action)
        twist = commanded if body.twist_map is None else body.twist_map @ commanded
        twist = twist + (0.0 if body.drift is None else body.drift)
        h_rate = value.dh_dp @ twist[:3] + value.dh_dtheta @ twist[3:] + value.dh_dz @ z_rate(z, z_after, cbf.dt)
        residuals.append(h_rate + cbf.alpha * (value.h - cbf.margin))
    return np.array(residuals)
