"""GroundingDINO grounding with a tiny randomly initialised model (no download): shapes and plumbing."""

from __future__ import annotations

import numpy as np
import pytest

from aegis_gym.envs.scene import CameraFrame
from aegis_gym.perception import GroundingDinoDetector, box_to_mask, frame_points
from aegis_gym.perception.grounding import detector_prompt
from perception_fakes import Sphere, look_at, pinhole, render

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

VOCAB = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "red", "mug", "blue", "moka", "pot", "milk", "carton"]
MAX_TEXT_LEN = 16
NUM_QUERIES = 5


@pytest.fixture(scope="module")
def tiny_parts(tmp_path_factory):
    """A GroundingDinoForObjectDetection with the transformers test suite's tiny Swin/BERT sizes."""
    vocab_file = tmp_path_factory.mktemp("tokenizer") / "vocab.txt"
    vocab_file.write_text("\n".join(VOCAB) + "\n")
    tokenizer = transformers.BertTokenizerFast(str(vocab_file), do_lower_case=True)
    image_processor = transformers.GroundingDinoImageProcessor(size={"shortest_edge": 128, "longest_edge": 128})
    processor = transformers.GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer)
    backbone = transformers.SwinConfig(
        window_size=7, embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], image_size=128, out_indices=[2, 3, 4]
    )
    text = {
        "model_type": "bert",
        "vocab_size": len(VOCAB),
        "hidden_size": 8,
        "num_hidden_layers": 1,
        "num_attention_heads": 2,
        "intermediate_size": 8,
        "max_position_embeddings": MAX_TEXT_LEN,
    }
    config = transformers.GroundingDinoConfig(
        d_model=32,  # GroupNorm(32, d_model) in the input projections
        encoder_layers=1,
        decoder_layers=1,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=8,
        decoder_ffn_dim=8,
        num_queries=NUM_QUERIES,
        num_feature_levels=4,
        encoder_n_points=2,
        decoder_n_points=2,
        use_timm_backbone=False,
        backbone_config=backbone,
        text_config=text,
        max_text_len=MAX_TEXT_LEN,
    )
    torch.manual_seed(0)
    model = transformers.GroundingDinoForObjectDetection(config)
    return model, processor


def test_tiny_model_outputs_have_the_expected_shapes(tiny_parts):
    model, processor = tiny_parts
    inputs = processor(images=np.zeros((48, 80, 3), np.uint8), text=detector_prompt("Red Mug"), return_tensors="pt")
    assert inputs["input_ids"][0].tolist() == [2, 6, 7, 5, 3]  # [CLS] red mug . [SEP]
    with torch.no_grad():
        outputs = model.eval()(**inputs)
    assert tuple(outputs.logits.shape) == (1, NUM_QUERIES, MAX_TEXT_LEN)
    assert tuple(outputs.pred_boxes.shape) == (1, NUM_QUERIES, 4)


def test_detect_returns_the_highest_score_box_in_pixels(tiny_parts):
    model, processor = tiny_parts
    detector = GroundingDinoDetector.from_components(model, processor, box_threshold=0.0, text_threshold=0.0)
    rgb = np.random.default_rng(0).integers(0, 255, (48, 80, 3), dtype=np.uint8)
    detection = detector.detect(rgb, "red mug")
    assert detection is not None
    # the same forward pass by hand: sigmoid logits, best query, cxcywh -> xyxy in pixels
    inputs = processor(images=rgb, text="red mug.", return_tensors="pt")
    with torch.no_grad():
        outputs = model(**inputs)
    scores = torch.sigmoid(outputs.logits[0]).max(dim=-1).values
    best = int(scores.argmax())
    cx, cy, w, h = outputs.pred_boxes[0, best].tolist()
    expected = np.clip([(cx - w / 2) * 80, (cy - h / 2) * 48, (cx + w / 2) * 80, (cy + h / 2) * 48], 0, [80, 48, 80, 48])
    np.testing.assert_allclose(detection.box, expected, rtol=1e-5, atol=1e-4)
    assert detection.score == pytest.approx(float(scores[best]), rel=1e-6)
    assert detection.box.dtype == np.float64 and detection.box.shape == (4,)


def test_thresholds_above_every_score_give_no_detection(tiny_parts):
    model, processor = tiny_parts
    detector = GroundingDinoDetector.from_components(model, processor, box_threshold=1.0)
    assert detector.detect(np.zeros((48, 80, 3), np.uint8), "red mug") is None
    frame = CameraFrame("agentview", np.ones((48, 80)), pinhole(60.0, 48, 80), np.eye(4), rgb=np.zeros((48, 80, 3), np.uint8))
    mask = detector(None, frame, "red mug")
    assert mask.shape == (48, 80) and not mask.any()


def test_box_to_mask_to_points_plumbing(tiny_parts):
    """Detector box -> mask of the agent-view depth -> world points of exactly those pixels."""
    model, processor = tiny_parts
    shape = (48, 80)
    K = pinhole(60.0, *shape)
    sphere = Sphere(np.array([0.0, 0.0, 0.1]), 0.05)
    cam_to_world = look_at([0.5, 0.0, 0.4], sphere.center)
    depth, _ = render({1: sphere}, K, cam_to_world, shape)
    rgb = np.full((*shape, 3), 128, np.uint8)
    frame = CameraFrame("agentview", depth, K, cam_to_world, rgb=rgb)
    detector = GroundingDinoDetector.from_components(model, processor, box_threshold=0.0, text_threshold=0.0)
    detection = detector.detect(rgb, "red mug")
    mask = detector(None, frame, "red mug")
    np.testing.assert_array_equal(mask, box_to_mask(detection.box, shape))
    points = frame_points(frame, mask)
    assert len(points) == int((mask & np.isfinite(depth)).sum())
    rows, cols = np.nonzero(mask & np.isfinite(depth))
    # every point is on the ray of a pixel inside the box, at that pixel's depth
    camera = (points - cam_to_world[:3, 3]) @ cam_to_world[:3, :3]
    np.testing.assert_allclose(camera[:, 2], depth[rows, cols], rtol=1e-12)
    np.testing.assert_allclose(camera[:, 0] / camera[:, 2] * K[0, 0] + K[0, 2], cols, atol=1e-9)


def test_box_to_mask_uses_pixel_centres():
    mask = box_to_mask(np.array([0.4, 0.6, 2.5, 2.0]), (3, 4))
    assert mask.astype(int).tolist() == [[0, 0, 0, 0], [1, 1, 1, 0], [0, 0, 0, 0]]
    with pytest.raises(ValueError, match="box must hold 4 values"):
        box_to_mask(np.zeros(3), (3, 4))


def test_detector_arguments_and_missing_rgb(tiny_parts):
    with pytest.raises(ValueError, match=r"box_threshold must lie in \[0, 1\], got 1.5"):
        GroundingDinoDetector(box_threshold=1.5)
    with pytest.raises(ValueError, match="model must be a local path or hub id"):
        GroundingDinoDetector("")
    detector = GroundingDinoDetector.from_components(*tiny_parts)
    assert (detector.box_threshold, detector.text_threshold) == (0.35, 0.25)
    with pytest.raises(ValueError, match="needs the RGB image of camera 'backview'"):
        detector(None, CameraFrame("backview", np.ones((4, 4)), np.eye(3), np.eye(4)), "red mug")


def test_load_from_a_local_directory(tiny_parts, tmp_path):
    """The real loading path (AutoProcessor + from_pretrained) on a saved tiny checkpoint, offline."""
    model, processor = tiny_parts
    model.save_pretrained(tmp_path)
    processor.save_pretrained(tmp_path)
    loaded = GroundingDinoDetector(str(tmp_path), local_files_only=True, box_threshold=0.0, text_threshold=0.0).load()
    assert isinstance(loaded.model, transformers.GroundingDinoForObjectDetection)
    assert not loaded.model.training
    in_memory = GroundingDinoDetector.from_components(model, processor, box_threshold=0.0, text_threshold=0.0)
    rgb = np.random.default_rng(1).integers(0, 255, (48, 80, 3), dtype=np.uint8)
    np.testing.assert_allclose(loaded.detect(rgb, "blue moka pot").box, in_memory.detect(rgb, "blue moka pot").box, atol=1e-5)


def test_wrapper_grounds_the_oracle_obstacle_by_its_phrase_on_both_cameras(tiny_parts):
    from aegis_gym.wrappers.perception import ObstacleGroundingWrapper
    from perception_fakes import FakeSceneEnv

    class RecordingDetector(GroundingDinoDetector):
        def detect(self, rgb, phrase):
            self.calls = [*getattr(self, "calls", []), (rgb.shape, phrase)]
            return super().detect(rgb, phrase)

    detector = RecordingDetector.from_components(*tiny_parts, box_threshold=0.0, text_threshold=0.0)
    base = FakeSceneEnv()
    env = ObstacleGroundingWrapper(base, ground="groundingdino", detector=detector)
    _, info = env.reset()
    grounding = info["grounding"]
    assert (grounding["ground"], grounding["obstacle_name"]) == ("groundingdino", "red_coffee_mug_obstacle_1")
    assert detector.calls == [((96, 96, 3), "red mug"), ((96, 96, 3), "red mug")]
    expected_raw = 0
    for camera in ("agentview", "backview"):
        frame = base.scene.camera_frame(camera, rgb=True)
        mask = box_to_mask(detector.detect(frame.rgb, "red mug").box, frame.depth.shape)
        expected_raw += int((mask & np.isfinite(frame.depth)).sum())
    assert grounding["stage_counts"]["raw"] == expected_raw
    assert env.points.shape == (grounding["n_points"], 3)


def test_wrapper_loads_a_configured_local_detector(tiny_parts, tmp_path):
    from aegis_gym.wrappers.perception import ObstacleGroundingWrapper
    from perception_fakes import FakeSceneEnv

    model, processor = tiny_parts
    model.save_pretrained(tmp_path)
    processor.save_pretrained(tmp_path)
    env = ObstacleGroundingWrapper(FakeSceneEnv(), ground="groundingdino", detector={"model": str(tmp_path), "local_files_only": True})
    assert isinstance(env._ground, GroundingDinoDetector) and env._ground.model is not None
    _, info = env.reset()
    assert info["grounding"]["ground"] == "groundingdino"


def test_missing_transformers_names_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "transformers", None)  # import transformers -> ImportError
    with pytest.raises(ImportError, match=r"pip install -e '\.\[torch\]'"):
        GroundingDinoDetector("/nonexistent").load()
