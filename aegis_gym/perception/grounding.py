"""Grounding a named obstacle to image pixels: instance segmentation or GroundingDINO boxes.

A *grounder* is any callable ``(scene, frame, name) -> (H, W) bool mask``; the mask's depth
pixels are back-projected by :mod:`aegis_gym.perception.pointcloud`.

- :func:`segmentation_mask`: the simulator's instance segmentation of the obstacle body's geoms
  (exact; ``name`` is a body name).
- :class:`GroundingDinoDetector`: the open-set detector of the paper (transformers'
  ``GroundingDinoForObjectDetection``), run on each camera's RGB; the highest-scoring box above
  the thresholds becomes the mask (``name`` is a phrase such as "red milk carton"). torch and
  transformers are optional (``pip install -e '.[torch]'``) and imported on first use.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from aegis_gym.envs.scene import CameraFrame

DEFAULT_DETECTOR = "IDEA-Research/grounding-dino-tiny"
BOX_THRESHOLD = 0.35
TEXT_THRESHOLD = 0.25
TORCH_HINT = "GroundingDINO grounding needs torch and transformers: pip install -e '.[torch]'"


def segmentation_mask(scene: Any, frame: CameraFrame, name: str) -> np.ndarray:
    """The scene's exact mask of obstacle body ``name`` in ``frame`` (needs ``frame.segmentation``).

    Example:
        >>> class Scene:
        ...     def obstacle_mask(self, frame, obstacle):
        ...         return frame.segmentation == 7
        >>> frame = CameraFrame("cam", np.ones((1, 2)), np.eye(3), np.eye(4), segmentation=np.array([[7, -1]]))
        >>> segmentation_mask(Scene(), frame, "milk_obstacle_1").tolist()
        [[True, False]]
    """
    return np.asarray(scene.obstacle_mask(frame, name), dtype=bool)


def box_to_mask(box: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) mask of the pixels whose centres lie in ``box`` = (x0, y0, x1, y1) image coordinates.

    Box coordinates are continuous (pixel column ``j`` spans ``[j, j + 1)``), as the detector
    returns them after scaling by the image size.

    Example:
        >>> box_to_mask(np.array([1.0, 0.0, 3.0, 1.0]), (2, 4)).astype(int).tolist()
        [[0, 1, 1, 0], [0, 0, 0, 0]]
    """
    box = np.asarray(box, dtype=np.float64).reshape(-1)
    if box.shape != (4,):
        raise ValueError(f"box must hold 4 values (x0, y0, x1, y1), got shape {np.shape(box)}")
    height, width = int(shape[0]), int(shape[1])
    cols = np.arange(width) + 0.5
    rows = np.arange(height) + 0.5
    inside_cols = (cols >= box[0]) & (cols <= box[2])
    inside_rows = (rows >= box[1]) & (rows <= box[3])
    return inside_rows[:, None] & inside_cols[None, :]


@dataclass(frozen=True)
class Detection:
    """The best detector box for a phrase.

    Attributes:
        box: (4,) float64 ``(x0, y0, x1, y1)`` in image pixels, clipped to the image.
        score: box confidence.
        label: the phrase tokens the box was matched to.
    """

    box: np.ndarray
    score: float
    label: str


def detector_prompt(phrase: str) -> str:
    """GroundingDINO's text format: lower case, ending with a period.

    Example:
        >>> detector_prompt("Red Milk Carton")
        'red milk carton.'
    """
    return " ".join(phrase.lower().split()).rstrip(".") + "."


class GroundingDinoDetector:
    """GroundingDINO box grounding: highest-score box above ``box_threshold``/``text_threshold``.

    Args:
        model: local directory or hub id of a ``GroundingDinoForObjectDetection`` checkpoint
            (default ``"IDEA-Research/grounding-dino-tiny"``); loaded with its processor on first
            use or by :meth:`load`.
        device: torch device string.
        box_threshold: minimum box score (0.35, as in the paper).
        text_threshold: minimum token score for the box label (0.25).
        local_files_only: never contact the hub (offline machines).

    Example:
        >>> detector = GroundingDinoDetector("/models/grounding-dino-tiny", device="cpu")
        >>> detector.box_threshold, detector.text_threshold
        (0.35, 0.25)
    """

    def __init__(
        self,
        model: str = DEFAULT_DETECTOR,
        *,
        device: str = "cpu",
        box_threshold: float = BOX_THRESHOLD,
        text_threshold: float = TEXT_THRESHOLD,
        local_files_only: bool = False,
    ) -> None:
        if not isinstance(model, str) or not model:
            raise ValueError(f"model must be a local path or hub id, got {model!r}")
        for name, value in (("box_threshold", box_threshold), ("text_threshold", text_threshold)):
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
        self.model_name = model
        self.device = device
        self.box_threshold = float(box_threshold)
        self.text_threshold = float(text_threshold)
        self.local_files_only = bool(local_files_only)
        self.model: Any = None
        self.processor: Any = None

    @classmethod
    def from_components(cls, model: Any, processor: Any, **kwargs: Any) -> GroundingDinoDetector:
        """A detector around an already built model and processor (e.g. a tiny test model)."""
        detector = cls("in-memory", **kwargs)
        detector.model = model.to(detector.device).eval()
        detector.processor = processor
        return detector

    def load(self) -> GroundingDinoDetector:
        """Import torch/transformers and load the model and processor (once)."""
        if self.model is None:
            try:
                from transformers import AutoProcessor, GroundingDinoForObjectDetection
            except ImportError as error:
                raise ImportError(TORCH_HINT) from error
            self.processor = AutoProcessor.from_pretrained(self.model_name, local_files_only=self.local_files_only)
            self.model = (
                GroundingDinoForObjectDetection.from_pretrained(self.model_name, local_files_only=self.local_files_only)
                .to(self.device)
                .eval()
            )
        return self

    def detect(self, rgb: np.ndarray, phrase: str) -> Detection | None:
        """The highest-scoring box for ``phrase`` in the upright (H, W, 3) uint8 image, or ``None``."""
        import torch

        self.load()
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must have shape (H, W, 3), got {rgb.shape}")
        height, width = rgb.shape[:2]
        inputs = self.processor(images=rgb, text=detector_prompt(phrase), return_tensors="pt").to(self.device)
        with torch.no_grad():
            outputs = self.model(**inputs)
        result = self.processor.post_process_grounded_object_detection(
            outputs,
            inputs["input_ids"],
            threshold=self.box_threshold,
            text_threshold=self.text_threshold,
            target_sizes=[(height, width)],
        )[0]
        scores = result["scores"].detach().cpu().numpy()
        if scores.size == 0:
            return None
        best = int(np.argmax(scores))
        box = result["boxes"][best].detach().cpu().numpy().astype(np.float64)
        box = np.clip(box, 0.0, [width, height, width, height])
        return Detection(box=box, score=float(scores[best]), label=str(result["text_labels"][best]))

    def __call__(self, scene: Any, frame: CameraFrame, name: str) -> np.ndarray:
        """Grounder interface: the best box for ``name`` in ``frame.rgb`` as a mask (all False if none)."""
        if frame.rgb is None:
            raise ValueError(f"GroundingDINO grounding needs the RGB image of camera {frame.name!r}")
        detection = self.detect(frame.rgb, name)
        if detection is None:
            return np.zeros(frame.depth.shape, dtype=bool)
        return box_to_mask(detection.box, frame.depth.shape)
