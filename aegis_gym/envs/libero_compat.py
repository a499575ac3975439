"""What SafeLIBERO adds to LIBERO: obstacle object classes and the ``backview`` camera.

Kept apart from :mod:`aegis_gym.envs.safelibero` because it imports LIBERO, which imports robosuite
and MuJoCo; nothing here runs at ``import aegis_gym``.
"""

from __future__ import annotations

import functools
from pathlib import Path

OBSTACLE_JOINTS = ({"type": "free", "damping": "0.0005"},)


def register_obstacle_objects(assets_dir: Path) -> list[str]:
    """Register one robosuite ``MujocoXMLObject`` class per category folder of ``assets_dir``.

    LIBERO parses a BDDL object ``x - moka_pot_obstacle`` by looking up ``moka_pot_obstacle`` in its
    object registry; the SafeLIBERO categories (obstacles and their pedestals) are not in LIBERO, so
    they are added here before the first BDDL is parsed. Idempotent.

    Returns:
        The registered category names.
    """
    from libero.libero.envs.base_object import OBJECTS_DICT
    from robosuite.models.objects import MujocoXMLObject

    registered = []
    for folder in sorted(Path(assets_dir).iterdir()):
        xml = folder / f"{folder.name}.xml"
        if not xml.is_file():
            continue
        category = folder.name
        existing = OBJECTS_DICT.get(category)
        if existing is not None and getattr(existing, "xml_path", None) == str(xml):
            registered.append(category)
            continue

        def __init__(self, name=category, obj_name=category, joints=None, _xml=str(xml), _category=category):
            MujocoXMLObject.__init__(
                self,
                _xml,
                name=name,
                joints=[dict(j) for j in OBSTACLE_JOINTS] if joints is None else joints,
                obj_type="all",
                duplicate_collision_geoms=False,
            )
            self.category_name = _category
            self.rotation = (0, 0)
            self.rotation_axis = "x"
            self.object_properties = {"vis_site_names": {}}

        cls = type(
            "".join(part.capitalize() for part in category.split("_")),
            (MujocoXMLObject,),
            {"__init__": __init__, "xml_path": str(xml)},
        )
        OBJECTS_DICT[category] = cls
        registered.append(category)
    return registered


def instruction(bddl_path: Path) -> str:
    """The scenario's language instruction (the BDDL ``:language`` field)."""
    from libero.libero.envs import bddl_utils

    return bddl_utils.get_problem_info(str(bddl_path))["language_instruction"]


def problem_class_with_camera(bddl_path: Path, camera: str, pos, quat):
    """LIBERO's problem class for ``bddl_path``, with one extra fixed camera in the arena.

    ``quat`` is MuJoCo (w, x, y, z). The camera is added in ``_setup_camera``, i.e. before the
    model compiles, so it is part of the model like LIBERO's own cameras.
    """
    import libero.libero.envs  # noqa: F401 - registers LIBERO's problem classes
    from libero.libero.envs import bddl_utils
    from libero.libero.envs.bddl_base_domain import TASK_MAPPING

    problem = bddl_utils.get_problem_info(str(bddl_path))["problem_name"].lower()
    if problem not in TASK_MAPPING:
        raise ValueError(f"{bddl_path}: unknown LIBERO problem {problem!r}; known: {sorted(TASK_MAPPING)}")
    return _with_camera(TASK_MAPPING[problem], camera, tuple(map(float, pos)), tuple(map(float, quat)))


@functools.lru_cache(maxsize=None)
def _with_camera(base, camera: str, pos: tuple, quat: tuple):
    def _setup_camera(self, mujoco_arena):
        base._setup_camera(self, mujoco_arena)
        mujoco_arena.set_camera(camera_name=camera, pos=list(pos), quat=list(quat))

    # LIBERO asserts that the class name equals the BDDL problem name, so the subclass keeps it.
    return type(base.__name__, (base,), {"_setup_camera": _setup_camera, "__module__": __name__})
