"""OpenVLAOFTPolicy against a local deploy.py-protocol HTTP server written here, independently."""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from aegis_gym.policies.errors import PolicyServerError, PolicyServerTimeout, PolicyServerUnreachable
from aegis_gym.policies.openvla_oft import OpenVLAOFTPolicy, gripper_to_libero
from aegis_gym.policies.preprocess import resize_jpeg_lanczos

INSTRUCTION = "pick up the black bowl and place it on the plate"
BACKGROUND = 60


def decode_json_numpy(text: bytes):
    def hook(obj):
        if "__numpy__" in obj:
            return np.frombuffer(base64.b64decode(obj["__numpy__"]), dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
        return obj

    return json.loads(text, object_hook=hook)


def encode_actions(actions: np.ndarray) -> bytes:
    """deploy.py's reply: a JSON list of json-numpy-encoded (7,) float32 arrays."""
    rows = [
        {"__numpy__": base64.b64encode(row.astype("<f4").tobytes()).decode(), "dtype": "<f4", "shape": [7]}
        for row in actions
    ]
    return json.dumps(rows).encode()


def oft_chunk(query: int, horizon: int = 8) -> np.ndarray:
    """Chunk ``query``: action i = [query, i, 0, 0, 0, 0, g] with OFT's gripper g = 1 (open) for even i."""
    actions = np.zeros((horizon, 7))
    actions[:, 0] = query
    actions[:, 1] = np.arange(horizon)
    actions[:, 6] = (np.arange(horizon) % 2 == 0).astype(float)
    return actions


class OFTServer:
    """A minimal deploy.py: ``POST /act`` answers per ``behaviour(n)`` for request number n (1-based).

    ``"chunk"`` (8 actions), ``"error"`` (deploy.py's JSON string "error"), ``"error_dict"``,
    ``"http500"``, ``"slow"`` (reply after 0.5 s), ``"short"`` (3 actions).
    """

    def __init__(self, behaviour=lambda n: "chunk") -> None:
        self.behaviour = behaviour
        self.requests: list[dict] = []
        self.content_types: list[str] = []
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def do_HEAD(self):
                self.send_response(404)
                self.end_headers()

            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                owner.content_types.append(self.headers["Content-Type"])
                owner.requests.append(decode_json_numpy(body))
                what = owner.behaviour(len(owner.requests))
                status, reply = 200, encode_actions(oft_chunk(len(owner.requests)))
                if what == "error":
                    reply = b'"error"'
                elif what == "error_dict":
                    reply = b'{"error": "instruction must be a string"}'
                elif what == "http500":
                    status, reply = 500, b"Internal Server Error: CUDA out of memory"
                elif what == "short":
                    reply = encode_actions(oft_chunk(len(owner.requests), horizon=3))
                elif what == "slow":
                    time.sleep(0.5)
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(reply)))
                    self.end_headers()
                    self.wfile.write(reply)
                except OSError:
                    pass

            def log_message(self, format, *args):
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, args=(0.01,), daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()


@pytest.fixture
def serve():
    servers = []

    def start(**kwargs) -> OFTServer:
        servers.append(OFTServer(**kwargs))
        return servers[-1]

    yield start
    for server in servers:
        server.stop()


def observation() -> dict:
    """Raw (upside-down) 256 x 256 LIBERO images: a red mark in the raw top-left of the agent view,
    a blue one in the raw top-right of the wrist view."""
    agent = np.full((256, 256, 3), BACKGROUND, np.uint8)
    agent[:64, :64] = (255, 0, 0)
    wrist = np.full((256, 256, 3), BACKGROUND, np.uint8)
    wrist[:64, -64:] = (0, 0, 255)
    return {
        "agentview_image": agent,
        "robot0_eye_in_hand_image": wrist,
        "robot0_eef_pos": np.array([-0.05, 0.0, 1.1]),
        "robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0]),
        "robot0_gripper_qpos": np.array([0.039, -0.039]),
    }


def client(server: OFTServer, **kwargs) -> OpenVLAOFTPolicy:
    kwargs.setdefault("timeout_s", 2.0)
    kwargs.setdefault("connect_deadline_s", 1.0)
    return OpenVLAOFTPolicy(host="127.0.0.1", port=server.port, **kwargs)


def assert_colour(pixel, colour, tolerance=40):
    assert np.abs(pixel.astype(int) - np.array(colour)).max() <= tolerance, (tuple(pixel), colour)


def test_gripper_is_binarised_and_inverted_to_libero_convention():
    actions = np.zeros((5, 7))
    actions[:, :6] = 0.25
    actions[:, 6] = [0.0, 0.2, 0.5, 0.8, 1.0]
    out = gripper_to_libero(actions)
    assert out[:, 6].tolist() == [1.0, 1.0, 0.0, -1.0, -1.0]
    assert (out[:, :6] == 0.25).all() and actions[0, 6] == 0.0


def test_jpeg_lanczos_resize_keeps_colours_and_layout():
    image = np.full((256, 256, 3), BACKGROUND, np.uint8)
    image[:128, :128] = (255, 0, 0)
    out = resize_jpeg_lanczos(image, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert_colour(out[50, 50], (255, 0, 0))
    assert_colour(out[170, 170], (BACKGROUND,) * 3, tolerance=3)
    with pytest.raises(ValueError, match="size must be an integer >= 1; got 0"):
        resize_jpeg_lanczos(image, 0)


def test_request_fields_dtypes_shapes_and_state(serve):
    server = serve()
    policy = client(server)
    policy.act(observation(), {"instruction": INSTRUCTION})
    policy.close()
    (request,) = server.requests
    assert server.content_types == ["application/json"]
    assert set(request) == {"full_image", "wrist_image", "state", "instruction"}
    assert request["instruction"] == INSTRUCTION
    for key in ("full_image", "wrist_image"):
        assert request[key].dtype == np.uint8 and request[key].shape == (224, 224, 3)
    assert request["state"].dtype == np.float64 and request["state"].shape == (8,)
    np.testing.assert_allclose(request["state"], [-0.05, 0.0, 1.1, np.pi, 0.0, 0.0, 0.039, -0.039], atol=1e-12)


def test_images_are_rotated_180_degrees_before_resizing(serve):
    server = serve()
    policy = client(server)
    policy.act(observation(), {"instruction": INSTRUCTION})
    policy.close()
    image, wrist = server.requests[0]["full_image"], server.requests[0]["wrist_image"]
    assert_colour(image[200, 200], (255, 0, 0))
    assert_colour(image[20, 20], (BACKGROUND,) * 3)
    assert_colour(wrist[200, 20], (0, 0, 255))
    assert_colour(wrist[20, 200], (BACKGROUND,) * 3)


def test_whole_chunk_of_eight_executes_in_order_with_libero_gripper(serve):
    server = serve()
    policy = client(server)
    executed = [policy.act(observation(), {"instruction": INSTRUCTION}) for _ in range(10)]
    policy.close()
    assert [(int(a[0]), int(a[1])) for a in executed] == [(1, i) for i in range(8)] + [(2, 0), (2, 1)]
    assert [a[6] for a in executed] == [-1.0, 1.0] * 5
    assert len(server.requests) == 2 and policy.queries == 2


def test_replan_steps_is_configurable(serve):
    server = serve()
    policy = client(server, replan_steps=3)
    executed = [policy.act(observation(), {"instruction": INSTRUCTION}) for _ in range(7)]
    policy.close()
    assert [(int(a[0]), int(a[1])) for a in executed] == [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2), (3, 0)]


@pytest.mark.parametrize(
    ("behaviour", "message"),
    [
        ("http500", r"answered HTTP 500: Internal Server Error: CUDA out of memory"),
        ("error", r"answered 'error' \(deploy\.py logs the traceback on the server\)"),
        ("error_dict", r"reported an error: instruction must be a string"),
        ("short", r"shape \(3, 7\); expected \(H, 7\) with H >= replan_steps = 8"),
    ],
)
def test_server_errors_raise_with_the_servers_text(serve, behaviour, message):
    server = serve(behaviour=lambda n: behaviour)
    policy = client(server)
    with pytest.raises(PolicyServerError, match=message):
        policy.act(observation(), {"instruction": INSTRUCTION})
    policy.close()
    assert len(server.requests) == 1


def test_timeout_is_retried_then_raised(serve):
    server = serve(behaviour=lambda n: "slow" if n <= 2 else "chunk")
    policy = client(server, timeout_s=0.15, max_retries=1)
    with pytest.raises(PolicyServerTimeout, match=r"sent no reply within 0\.15 s \(1 retries\)"):
        policy.act(observation(), {"instruction": INSTRUCTION})
    assert len(server.requests) == 2
    assert int(policy.act(observation(), {"instruction": INSTRUCTION})[0]) == 3
    policy.close()


def test_check_connection_accepts_any_http_answer(serve):
    server = serve()
    policy = client(server)
    policy.check_connection()
    policy.close()
    assert server.requests == []


def test_dead_server_fails_within_the_deadline_naming_url_and_fix():
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    policy = OpenVLAOFTPolicy(host="127.0.0.1", port=port, connect_deadline_s=0.3, timeout_s=1.0)
    pattern = rf"http://127\.0\.0\.1:{port}/act within 0\.3 s .*vla-scripts/deploy\.py"
    start = time.monotonic()
    with pytest.raises(PolicyServerUnreachable, match=pattern):
        policy.check_connection()
    with pytest.raises(PolicyServerUnreachable, match=pattern):
        policy.act(observation(), {"instruction": INSTRUCTION})
    assert 0.6 <= time.monotonic() - start < 2.5
    policy.close()


def test_bad_arguments_and_inputs_fail_fast():
    with pytest.raises(ValueError, match="max_retries must be an integer >= 0; got -1"):
        OpenVLAOFTPolicy(max_retries=-1)
    with pytest.raises(ValueError, match="resize must be an integer >= 1; got 0"):
        OpenVLAOFTPolicy(resize=0)
    assert OpenVLAOFTPolicy(host="https://vla.example.org/", port=None).url == "https://vla.example.org/act"
    obs = observation()
    del obs["robot0_eef_quat"]
    with pytest.raises(KeyError, match="observation has no 'robot0_eef_quat'"):
        OpenVLAOFTPolicy().build_request(obs, {"instruction": INSTRUCTION})
    obs = observation()
    obs["robot0_gripper_qpos"] = np.zeros(3)
    with pytest.raises(ValueError, match=r"obs\['robot0_gripper_qpos'\] must have shape \(2,\), got \(3,\)"):
        OpenVLAOFTPolicy().build_request(obs, {"instruction": INSTRUCTION})
