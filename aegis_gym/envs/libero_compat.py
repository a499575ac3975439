"""What SafeLIBERO adds to LIBERO (obstacle object classes, the ``backview`` camera), and a quiet import.

Kept apart from :mod:`aegis_gym.envs.safelibero` because it imports LIBERO, which imports robosuite
and MuJoCo; nothing here runs at ``import aegis_gym``.

:func:`quiet_imports` is the one place aegis_gym first imports robosuite. robosuite prints, on every
import, three warnings asking for a private macro file (its defaults are what aegis_gym uses), its
``robosuite.wrappers`` prints a hint about the old ``gym`` package on stdout, and PyOpenGL logs at
INFO that it runs without ``OpenGL_accelerate``; none of them is actionable, and they land in the
middle of a benchmark's JSON or the main job's table. Anything else they print still shows.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import sys
import warnings
from pathlib import Path

OBSTACLE_JOINTS = ({"type": "free", "damping": "0.0005"},)
_MACRO_FILE_HINTS = ("No private macro file found", "It is recommended to use a private macro file",
                     "To setup, run:")
_GYM_HINT = "make sure gym is installed if you want to use the GymWrapper"


def _not_a_macro_file_hint(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith(_MACRO_FILE_HINTS)


@functools.lru_cache(maxsize=None)
def quiet_imports() -> None:
    """Import robosuite (and through it LIBERO's dependencies and PyOpenGL) without import-time noise.

    Idempotent; call it before anything imports robosuite (if robosuite was imported first, its
    warnings have already been printed).
    """
    logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)
    logging.getLogger("robosuite_logs").addFilter(_not_a_macro_file_hint)
    printed = io.StringIO()
    with warnings.catch_warnings(), contextlib.redirect_stdout(printed):
        warnings.filterwarnings("ignore", message="The 'warn' method is deprecated", category=DeprecationWarning)
        import robosuite  # noqa: F401
        import robosuite.wrappers  # noqa: F401 - imported by robosuite.utils.camera_utils; prints the gym hint
    leftover = [line for line in printed.getvalue().splitlines() if _GYM_HINT not in line]
    if leftover:
        print("\n".join(leftover), file=sys.stdout)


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
