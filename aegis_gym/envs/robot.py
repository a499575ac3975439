"""Robot-side geometry and kinematics on a MuJoCo model: what whole-robot protection reads.

Pure functions and small classes over ``mujoco.MjModel`` / ``mujoco.MjData`` (no robosuite, no
LIBERO), used by :class:`aegis_gym.envs.safelibero.SafeLiberoScene`:

- :func:`geom_points` / :func:`body_points`: the points that bound a geom's or a body's shape
  (mesh vertices; box corners; points on spheres, capsules, cylinders), in the body frame or in the
  world frame. They size the arm-link ellipsoids (MVEE of a link's collision geometry) and the
  carried object's ellipsoid (oracle grounding: the held object's own geometry).
- :class:`ArmKinematics`: per protected link, the world pose and the 6×6 map from the commanded
  end-effector twist to the link's twist under operational-space control, plus the drift of the
  posture null space (docs/design.md, "Whole-robot protection").
- :func:`held_object`: which object the gripper holds (both fingers touch it).

The twist map. OSC_POSE realises an end-effector twist ξ = [v; ω] (world frame, about the EE
site) through joint velocities q̇ = J⁺ξ + N q̇, with the dynamically consistent inverse
J⁺ = M⁻¹Jᵀ(J M⁻¹ Jᵀ)⁻¹ (M: the arm's joint-space inertia, as the controller uses it; J: the EE
site's 6×n Jacobian) and N = I − J⁺J. A link L with body Jacobian J_L (linear velocity of the
body origin and angular velocity, world frame) then moves with

    [v_L; ω_L] = T_L ξ + d_L,   T_L = J_L J⁺,   d_L = J_L N q̇.

Given the measured q̇ and ξ = J q̇, this is exact (J_L q̇); as a model of how the *command* moves
the link it is exact up to how the posture null-space motion d_L evolves. A joint within
``LIMIT_MARGIN`` of its range's end is treated as locked (its column leaves J, J_L and M): a
stretched Panda's elbow (joint 4 at its −0.07 rad limit when reaching far) cannot straighten
further, and a map that counts on it predicts forearm motions the arm never makes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numba
import numpy as np

__all__ = ["ArmKinematics", "LinkKinematics", "body_points", "geom_points", "held_object", "rigid_subtree_points"]

LIMIT_MARGIN = 0.01
"""rad: a joint this close to a limit counts as locked there (its column leaves the twist maps)."""
_ROUND_SAMPLES = 12
"""Points per circle used to bound round primitives (spheres, capsules, cylinders, ellipsoids)."""


def _circle(radius: float, count: int = _ROUND_SAMPLES) -> np.ndarray:
    angles = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)


def _primitive_points(geom_type: int, size: np.ndarray) -> np.ndarray:
    """Points on a primitive's surface, in the geom frame (their hull approximates the shape)."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    kind = mujoco.mjtGeom
    if geom_type == kind.mjGEOM_BOX:
        return signs * size[:3]
    if geom_type in (kind.mjGEOM_SPHERE, kind.mjGEOM_ELLIPSOID):
        radii = np.full(3, size[0]) if geom_type == kind.mjGEOM_SPHERE else size[:3]
        points = [np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])]
        for polar in np.linspace(0.0, np.pi, 7)[1:-1]:
            ring = _circle(np.sin(polar))
            points.append(np.column_stack([ring, np.full(len(ring), np.cos(polar))]))
        return np.concatenate(points) * radii
    if geom_type in (kind.mjGEOM_CAPSULE, kind.mjGEOM_CYLINDER):
        radius, half = float(size[0]), float(size[1])
        ring = _circle(radius)
        caps = [np.column_stack([ring, np.full(len(ring), z)]) for z in (-half, half)]
        if geom_type == kind.mjGEOM_CAPSULE:
            caps.append(np.array([[0.0, 0.0, half + radius], [0.0, 0.0, -half - radius]]))
            for z in (-half, half):
                small = _circle(radius * np.sqrt(0.5))
                caps.append(np.column_stack([small, np.full(len(small), z + np.sign(z) * radius * np.sqrt(0.5))]))
        return np.concatenate(caps)
    raise ValueError(f"geom type {geom_type} has no bounded shape (planes, heightfields, SDFs are not supported)")


def geom_points(model: mujoco.MjModel, geom: int) -> np.ndarray:
    """(n, 3) points bounding geom ``geom``'s shape, in the frame of the body it belongs to.

    Meshes give their vertices; primitives give points on their surface (box corners, rings on
    round shapes), so the points' convex hull is (or tightly approximates) the geom.
    """
    geom_type = int(model.geom_type[geom])
    if geom_type == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = int(model.geom_dataid[geom])
        start, count = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
        local = np.asarray(model.mesh_vert[start:start + count], dtype=np.float64)
    else:
        local = _primitive_points(geom_type, np.asarray(model.geom_size[geom], dtype=np.float64))
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, np.asarray(model.geom_quat[geom], dtype=np.float64))
    return local @ rotation.reshape(3, 3).T + np.asarray(model.geom_pos[geom], dtype=np.float64)


def _collides(model: mujoco.MjModel, geoms: np.ndarray) -> np.ndarray:
    return (np.asarray(model.geom_contype)[geoms] | np.asarray(model.geom_conaffinity)[geoms]) != 0


def body_points(
    model: mujoco.MjModel, data: mujoco.MjData | None, body: int, *, collision: bool = True, subtree: bool = False
) -> np.ndarray:
    """(n, 3) points bounding a body's geoms: in the body frame, or in the world frame with ``data``.

    Args:
        model: the compiled model.
        data: ``None`` for body-frame points; otherwise the state whose ``geom_xpos``/``geom_xmat``
            pose the points in the world (then ``subtree`` may include child bodies).
        body: body id.
        collision: use the geoms that collide (contype or conaffinity set); when the body has none
            (robosuite's Panda ``link7`` has only visual meshes), its other geoms are used instead.
        subtree: also the geoms of every descendant body (world frame only).

    Returns:
        The points; (0, 3) when the body has no geom with a bounded shape.
    """
    if subtree and data is None:
        raise ValueError("subtree=True needs data: child bodies only share a frame in the world")
    bodies = [body]
    if subtree:
        parents = np.asarray(model.body_parentid)
        bodies = [b for b in range(model.nbody) if _is_in_subtree(parents, b, body)]
    geoms = np.flatnonzero(np.isin(np.asarray(model.geom_bodyid), bodies))
    if collision and len(geoms):
        colliding = geoms[_collides(model, geoms)]
        geoms = colliding if len(colliding) else geoms
    points = []
    for geom in geoms:
        try:
            local = geom_points(model, int(geom))
        except ValueError:
            continue
        if data is None:
            points.append(local)
            continue
        # geom_points is in the body frame; pose it through the geom's own world frame instead.
        rotation = np.empty(9)
        mujoco.mju_quat2Mat(rotation, np.asarray(model.geom_quat[geom], dtype=np.float64))
        in_geom = (local - np.asarray(model.geom_pos[geom])) @ rotation.reshape(3, 3)
        points.append(in_geom @ np.asarray(data.geom_xmat[geom]).reshape(3, 3).T + np.asarray(data.geom_xpos[geom]))
    return np.concatenate(points) if points else np.zeros((0, 3))


def rigid_subtree_points(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> np.ndarray:
    """(n, 3) points bounding the geoms of ``body`` and its descendants (:func:`body_points`), in ``body``'s frame.

    Read at ``data``'s pose, so exact for descendants that no joint moves relative to ``body``
    (a finger and its pad).
    """
    world = body_points(model, data, body, subtree=True)
    return (world - np.asarray(data.xpos[body])) @ np.asarray(data.xmat[body]).reshape(3, 3)


def _is_in_subtree(parents: np.ndarray, body: int, root: int) -> bool:
    while True:
        if body == root:
            return True
        if body == 0:
            return False
        body = int(parents[body])


@dataclass(frozen=True)
class LinkKinematics:
    """Pose and twist model of the protected links at one state (world frame).

    Attributes:
        names: link body names, in the order of the arrays.
        positions: (n, 3) body-frame origins.
        rotations: (n, 3, 3) body rotations (columns: body axes in the world).
        twist_maps: (n, 6, 6) T_L: [v_L; ω_L] of the body origin per commanded EE twist [v; ω].
        drift: (n, 6) d_L, the links' twist from the posture null-space motion (not the action).
        ee_twist: (6,) the end-effector site's measured twist [v; ω] = J q̇ (world frame).
    """

    names: tuple[str, ...]
    positions: np.ndarray
    rotations: np.ndarray
    twist_maps: np.ndarray
    drift: np.ndarray
    ee_twist: np.ndarray


class ArmKinematics:
    """Twist maps T_L = J_L J⁺ of chosen arm links (see the module docstring for the maths).

    Args:
        model, data: the simulator's model and data (read at every :meth:`compute`).
        ee_site: name of the end-effector site the controller tracks.
        arm_joints: names of the arm's joints, in the controller's order (their dofs are the
            columns of every Jacobian and the rows of M).
        links: names of the link bodies to report.

    Raises:
        ValueError: a link, joint or the site is not in the model; the message lists what the
            robot has.

    Example:
        >>> import mujoco
        >>> xml = '''<mujoco><worldbody><body name="l1"><joint name="j1" type="hinge" axis="0 0 1"/>
        ...   <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03"/><body name="l2" pos="0.3 0 0">
        ...   <joint name="j2" type="hinge" axis="0 0 1"/><geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03"/>
        ...   <site name="tip" pos="0.3 0 0"/></body></body></worldbody></mujoco>'''
        >>> model = mujoco.MjModel.from_xml_string(xml); data = mujoco.MjData(model)
        >>> data.qpos[:] = [0.3, 0.5]; mujoco.mj_forward(model, data)
        >>> kinematics = ArmKinematics(model, data, "tip", ["j1", "j2"], ["l2"]).compute()
        >>> kinematics.twist_maps.shape, kinematics.drift.shape
        ((1, 6, 6), (1, 6))
    """

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, ee_site: str, arm_joints: Sequence[str], links: Sequence[str]
    ) -> None:
        self.model, self.data = model, data
        self.site = _named_id(model, mujoco.mjtObj.mjOBJ_SITE, ee_site, "site")
        joints = [_named_id(model, mujoco.mjtObj.mjOBJ_JOINT, name, "joint") for name in arm_joints]
        self.dofs = np.array([int(model.jnt_dofadr[joint]) for joint in joints], dtype=np.int64)
        self._qpos = np.array([int(model.jnt_qposadr[joint]) for joint in joints], dtype=np.int64)
        limited = np.asarray(model.jnt_limited, dtype=bool)[joints]
        ranges = np.asarray(model.jnt_range, dtype=np.float64)[joints]
        # a joint counts as free strictly inside these (±inf for an unlimited joint)
        self._free_above = np.where(limited, ranges[:, 0], -np.inf) + LIMIT_MARGIN
        self._free_below = np.where(limited, ranges[:, 1], np.inf) - LIMIT_MARGIN
        self.names = tuple(links)
        self._body_ids = [_named_id(model, mujoco.mjtObj.mjOBJ_BODY, name, "body") for name in self.names]
        self.bodies = np.array(self._body_ids, dtype=np.int64)
        # Row 0 the EE site's body, row 1 + i link i's: which arm dofs move it (its dof ancestor chain, as mj_jac walks
        # it), and the subtree whose centre of mass the Jacobians are taken about (mj_jac's offset).
        site_body = int(model.site_bodyid[self.site])
        chains = [_dof_chain(model, body) for body in (site_body, *self._body_ids)]
        self._chain = np.array([[dof in chain for dof in self.dofs.tolist()] for chain in chains], dtype=np.bool_)
        self._roots = np.array([int(model.body_rootid[body]) for body in (site_body, *self._body_ids)], dtype=np.int64)
        self._mass_address = _mass_addresses(model, self.dofs)
        # views into ``data``'s buffers (fixed for its lifetime), so that each call reads them without a lookup
        self._xpos, self._xmat = data.xpos, data.xmat
        self._state = (data.cdof, data.subtree_com, data.site_xpos[self.site], self._xpos, self._xmat, data.qM,
                       data.qpos, data.qvel)

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) positions and (n, 3, 3) rotations of the links (cheap: no Jacobian)."""
        return self._xpos[self.bodies], self._xmat[self.bodies].reshape(-1, 3, 3)

    def compute(self) -> LinkKinematics:
        """The links' poses, twist maps and drift at the current ``data``."""
        return LinkKinematics(self.names, *_link_kinematics(*self._state, self.dofs, self._qpos, self.bodies, self._chain,
                                                            self._roots, self._mass_address, self._free_above,
                                                            self._free_below))


def _dof_chain(model: mujoco.MjModel, body: int) -> set[int]:
    """The dofs that move ``body``: its nearest body with dofs and up the dof parents (``mj_jac``'s walk)."""
    while body and not model.body_dofnum[body]:
        body = int(model.body_parentid[body])
    if not body:
        return set()
    dof, chain = int(model.body_dofadr[body] + model.body_dofnum[body] - 1), set()
    while dof >= 0:
        chain.add(dof)
        dof = int(model.dof_parentid[dof])
    return chain


def _mass_addresses(model: mujoco.MjModel, dofs: np.ndarray) -> np.ndarray:
    """(n, n) index into the sparse inertia ``qM`` of each entry M[dofs[i], dofs[j]] (-1: structurally zero).

    ``qM`` stores row i's entries from the diagonal out along the dof ancestors: M[i, i] at ``dof_Madr[i]``, then
    M[i, parent(i)], M[i, parent(parent(i))], … (what ``mj_fullM`` expands)."""
    address = {}
    for dof in range(model.nv):
        ancestor, index = dof, int(model.dof_Madr[dof])
        while ancestor >= 0:
            address[dof, ancestor] = address[ancestor, dof] = index
            ancestor, index = int(model.dof_parentid[ancestor]), index + 1
    return np.array([[address.get((i, j), -1) for j in dofs.tolist()] for i in dofs.tolist()], dtype=np.int64)


@numba.njit(cache=True)
def _link_kinematics(cdof, subtree_com, site_position, xpos, xmat, qM, qpos, qvel, dofs, qpos_index, bodies, chain,
                     roots, mass_address, free_above, free_below, rcond=1e-10):
    """The links' poses, T_L = J_L M⁻¹Jᵀ (J M⁻¹ Jᵀ)⁺, d_L = J_L q̇ − T_L J q̇ and J q̇ for all links at once (the module
    docstring): :class:`LinkKinematics`'s arrays, in its order, in small loops that read only the arm's entries.

    The Jacobians are ``mj_jac``'s (row 0 the EE site's, row 1 + i link i's, body ``bodies[i]``): per arm dof on the
    body's ``chain``, the angular part of ``cdof`` and its linear part plus ω × (point − ``subtree_com[root]``). M is
    the arm's block of the sparse ``qM`` (``mass_address``). A joint at its limit does not move on (the elbow of a
    stretched Panda): the map uses the others. M⁻¹Jᵀ comes from a Cholesky factor; the pseudo-inverse (as OSC_POSE
    uses) from a Jacobi eigendecomposition of J M⁻¹ Jᵀ, dropping eigenvalues below ``rcond``·max, so singular
    configurations (and arms with fewer than 6 joints) stay finite.
    """
    links, count = bodies.size, dofs.size
    arm = np.zeros((links + 1, 6, count))
    for body in range(links + 1):
        point = site_position if body == 0 else xpos[bodies[body - 1]]
        com = subtree_com[roots[body]]
        o0, o1, o2 = point[0] - com[0], point[1] - com[1], point[2] - com[2]
        for column in range(count):
            if chain[body, column]:
                motion = cdof[dofs[column]]
                w0, w1, w2 = motion[0], motion[1], motion[2]
                arm[body, 0, column] = motion[3] + (w1 * o2 - w2 * o1)
                arm[body, 1, column] = motion[4] + (w2 * o0 - w0 * o2)
                arm[body, 2, column] = motion[5] + (w0 * o1 - w1 * o0)
                arm[body, 3, column], arm[body, 4, column], arm[body, 5, column] = w0, w1, w2
    free = np.empty(count, dtype=np.int64)
    used = 0
    for column in range(count):
        angle = qpos[qpos_index[column]]
        if free_above[column] < angle < free_below[column]:
            free[used] = column
            used += 1
    # Cholesky factor of the free joints' inertia, then X = M⁻¹Jᵀ (used × 6)
    factor = np.zeros((used, used))
    for i in range(used):
        for j in range(i + 1):
            address = mass_address[free[i], free[j]]
            total = qM[address] if address >= 0 else 0.0
            for k in range(j):
                total -= factor[i, k] * factor[j, k]
            factor[i, j] = math.sqrt(total) if i == j else total / factor[j, j]
    solved = np.empty((used, 6))
    for row in range(6):
        for i in range(used):
            total = arm[0, row, free[i]]
            for k in range(i):
                total -= factor[i, k] * solved[k, row]
            solved[i, row] = total / factor[i, i]
        for i in range(used - 1, -1, -1):
            total = solved[i, row]
            for k in range(i + 1, used):
                total -= factor[k, i] * solved[k, row]
            solved[i, row] = total / factor[i, i]
    operational = np.empty((6, 6))  # J M⁻¹ Jᵀ, symmetric positive semi-definite
    for i in range(6):
        for j in range(i + 1):
            total = 0.0
            for k in range(used):
                total += arm[0, i, free[k]] * solved[k, j]
            operational[i, j] = operational[j, i] = total
    pseudo_inverse = _symmetric_pseudo_inverse(operational, rcond)
    joint_velocity = np.empty(count)
    for column in range(count):
        joint_velocity[column] = qvel[dofs[column]]
    twists = np.zeros((links + 1, 6))  # J q̇ of the EE (row 0) and of each link
    for body in range(links + 1):
        for row in range(6):
            total = 0.0
            for column in range(count):
                total += arm[body, row, column] * joint_velocity[column]
            twists[body, row] = total
    twist_maps, drift = np.empty((links, 6, 6)), np.empty((links, 6))
    positions, rotations = np.empty((links, 3)), np.empty((links, 3, 3))
    through = np.empty(6)
    for link in range(links):
        jacobian = arm[link + 1]
        for row in range(6):
            for j in range(6):  # (J_L M⁻¹Jᵀ)[row, j]
                total = 0.0
                for k in range(used):
                    total += jacobian[row, free[k]] * solved[k, j]
                through[j] = total
            for j in range(6):
                total = 0.0
                for k in range(6):
                    total += through[k] * pseudo_inverse[k, j]
                twist_maps[link, row, j] = total
            total = twists[link + 1, row]
            for k in range(6):
                total -= twist_maps[link, row, k] * twists[0, k]
            drift[link, row] = total
        for axis in range(3):
            positions[link, axis] = xpos[bodies[link], axis]
            for j in range(3):
                rotations[link, axis, j] = xmat[bodies[link], 3 * axis + j]
    return positions, rotations, twist_maps, drift, twists[0].copy()


@numba.njit(cache=True)
def _symmetric_pseudo_inverse(matrix, rcond, sweeps=30):
    """Pseudo-inverse of a symmetric positive semi-definite matrix: cyclic Jacobi rotations to its eigenvectors,
    eigenvalues at most ``rcond`` · the largest dropped (numpy's ``eigh`` route, without LAPACK's call overhead)."""
    size = matrix.shape[0]
    a = matrix.copy()
    vectors = np.eye(size)
    for _ in range(sweeps):
        off = 0.0
        for p in range(size):
            for q in range(p + 1, size):
                off += a[p, q] * a[p, q]
        if off == 0.0:
            break
        for p in range(size):
            for q in range(p + 1, size):
                apq = a[p, q]
                negligible = 100.0 * abs(apq)
                if abs(a[p, p]) + negligible == abs(a[p, p]) and abs(a[q, q]) + negligible == abs(a[q, q]):
                    a[p, q] = a[q, p] = 0.0  # below the diagonal's last bit (Numerical Recipes' test)
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(size):  # A ← A·R, then Rᵀ·A: rows/columns p and q
                    akp, akq = a[k, p], a[k, q]
                    a[k, p], a[k, q] = c * akp - s * akq, s * akp + c * akq
                for k in range(size):
                    apk, aqk = a[p, k], a[q, k]
                    a[p, k], a[q, k] = c * apk - s * aqk, s * apk + c * aqk
                for k in range(size):
                    vkp, vkq = vectors[k, p], vectors[k, q]
                    vectors[k, p], vectors[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    largest = 0.0
    for k in range(size):
        largest = max(largest, a[k, k])
    inverse = np.zeros((size, size))
    for k in range(size):
        value = a[k, k]
        if value > rcond * largest:
            for i in range(size):
                scaled = vectors[i, k] / value
                for j in range(size):
                    inverse[i, j] += scaled * vectors[j, k]
    return inverse


def _named_id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str, label: str) -> int:
    index = mujoco.mj_name2id(model, kind, name)
    if index < 0:
        count = {"site": model.nsite, "joint": model.njnt, "body": model.nbody}[label]
        names = [mujoco.mj_id2name(model, kind, i) for i in range(count)]
        robot = [n for n in names if n and n.startswith(("robot", "gripper"))] or [n for n in names if n]
        plural = {"body": "bodies"}.get(label, f"{label}s")
        raise ValueError(f"the robot has no {label} {name!r}; its {plural} are {robot}")
    return int(index)


def held_object(
    contact_geoms: np.ndarray, left_finger: np.ndarray, right_finger: np.ndarray, geom_object: np.ndarray
) -> int:
    """The object both fingers touch (the gripper holds it), or -1.

    Args:
        contact_geoms: (n, 2) geom ids of the active contacts (``data.contact.geom``).
        left_finger, right_finger: (ngeom,) bool masks of each finger's geoms (pads included).
        geom_object: (ngeom,) index of the movable object each geom belongs to, -1 for none.

    Returns:
        The object index (into whatever list ``geom_object`` indexes), -1 when no object is
        touched by both fingers; if several are, the one with the most finger contacts.

    Example:
        >>> left = np.array([True, False, False, False]); right = np.array([False, True, False, False])
        >>> owner = np.array([-1, -1, 0, 1])
        >>> held_object(np.array([[0, 2], [3, 1], [2, 1]]), left, right, owner)
        0
    """
    contact_geoms = np.asarray(contact_geoms, dtype=np.int64).reshape(-1, 2)
    if len(contact_geoms) == 0:
        return -1
    first, second = contact_geoms[:, 0], contact_geoms[:, 1]
    scores: dict[int, list[int]] = {}
    for finger_geom, other in ((first, second), (second, first)):
        for side, mask in enumerate((left_finger, right_finger)):
            touching = geom_object[other[mask[finger_geom]]]
            for obj in touching[touching >= 0].tolist():
                scores.setdefault(obj, [0, 0])[side] += 1
    both = [(left + right, obj) for obj, (left, right) in scores.items() if left and right]
    return max(both)[1] if both else -1
