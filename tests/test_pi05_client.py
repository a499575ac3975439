"""Pi05Policy against a local openpi-protocol server written here, independently of the client."""

from __future__ import annotations

import http
import math
import socket
import threading
import time

import msgpack
import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.server

from aegis_gym.policies.errors import PolicyServerError, PolicyServerTimeout, PolicyServerUnreachable
from aegis_gym.policies.pi05 import Pi05Policy, pack, unpack
from aegis_gym.policies.preprocess import resize_with_pad, rotate_180

INSTRUCTION = "put the bowl on the plate"
METADATA = {"action_horizon": 10, "config": "pi05_libero"}
BACKGROUND = 100


def server_encode(obj):
    def default(value):
        if isinstance(value, np.ndarray):
            shape = list(value.shape)
            return {b"__ndarray__": True, b"data": value.tobytes(), b"dtype": value.dtype.str, b"shape": shape}
        raise TypeError(type(value))

    return msgpack.packb(obj, default=default)


def server_decode(frame):
    def hook(obj):
        if b"__ndarray__" in obj:
            return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"dtype"])).reshape(obj[b"shape"])
        return obj

    return msgpack.unpackb(frame, object_hook=hook)


def chunk(query: int, horizon: int = 10) -> np.ndarray:
    """Chunk number ``query``: action i is [query, i, 0, 0, 0, 0, 0], float32 like openpi's."""
    actions = np.zeros((horizon, 7), dtype=np.float32)
    actions[:, 0] = query
    actions[:, 1] = np.arange(horizon)
    return actions


class OpenpiServer:
    """A minimal openpi websocket server: metadata first, then one reply per request.

    ``behaviour(n)`` decides what request number n (1-based) gets: ``"chunk"``, ``"drop"`` (close
    without replying), ``"text"`` (an error text frame, then close), ``"slow"`` (reply late) or
    ``"no_actions"`` (a reply without actions).
    """

    def __init__(self, behaviour=lambda n: "chunk", api_key: str | None = None, horizon: int = 10) -> None:
        self.behaviour = behaviour
        self.api_key = api_key
        self.horizon = horizon
        self.requests: list[dict] = []
        self.auth_headers: list[str | None] = []
        self.connections = 0
        self._server = websockets.sync.server.serve(
            self._handle, "127.0.0.1", 0, compression=None, max_size=None, process_request=self._check_key
        )
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def _check_key(self, connection, request):
        header = request.headers.get("Authorization")
        self.auth_headers.append(header)
        if self.api_key is not None and header != f"Api-Key {self.api_key}":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "bad key\n")
        return None

    def _handle(self, ws) -> None:
        self.connections += 1
        try:
            ws.send(server_encode(METADATA))
            for frame in ws:
                self.requests.append(server_decode(frame))
                what = self.behaviour(len(self.requests))
                if what == "drop":
                    ws.close()
                    return
                if what == "text":
                    ws.send("Traceback (most recent call last):\nKeyError: 'observation/image'")
                    ws.close(code=1011)
                    return
                if what == "slow":
                    time.sleep(0.5)
                if what == "no_actions":
                    ws.send(server_encode({"error": "none"}))
                    continue
                reply = {"actions": chunk(len(self.requests), self.horizon), "server_timing": {"infer_ms": 1.0}}
                ws.send(server_encode(reply))
        except websockets.exceptions.ConnectionClosed:
            pass

    def __enter__(self) -> OpenpiServer:
        return self

    def __exit__(self, *exc_info) -> None:
        self._server.shutdown()
        self._thread.join(timeout=2)


def marked_image(mark_rows: slice, mark_cols: slice, colour, shape=(100, 200)) -> np.ndarray:
    image = np.full((*shape, 3), BACKGROUND, dtype=np.uint8)
    image[mark_rows, mark_cols] = colour
    return image


def observation() -> dict:
    """Raw (upside-down) 100 x 200 images, marks in the raw top-left (agent) and bottom-left (wrist)."""
    half = math.sqrt(0.5)
    return {
        "agentview_image": marked_image(slice(0, 10), slice(0, 20), (255, 0, 0)),
        "robot0_eye_in_hand_image": marked_image(slice(90, 100), slice(0, 20), (0, 255, 0)),
        "robot0_eef_pos": np.array([0.1, -0.2, 0.9]),
        "robot0_eef_quat": np.array([0.0, 0.0, half, half]),
        "robot0_gripper_qpos": np.array([0.03, -0.03]),
    }


def client(server: OpenpiServer, **kwargs) -> Pi05Policy:
    kwargs.setdefault("timeout_s", 2.0)
    kwargs.setdefault("connect_deadline_s", 1.0)
    return Pi05Policy(host="127.0.0.1", port=server.port, **kwargs)


def closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_pack_uses_openpi_wire_format_and_unpack_reads_both_key_kinds():
    frame = pack({"a": np.arange(6, dtype=np.int16).reshape(2, 3), "s": np.float32(1.5), "p": "text"})
    raw = msgpack.unpackb(frame)
    data = np.arange(6, dtype="<i2").tobytes()
    assert raw["a"] == {b"__ndarray__": True, b"data": data, b"dtype": "<i2", b"shape": [2, 3]}
    assert raw["s"] == {b"__npgeneric__": True, b"data": 1.5, b"dtype": "<f4"}
    decoded = unpack(frame)
    assert decoded["a"].dtype == np.int16 and decoded["a"].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert decoded["s"] == np.float32(1.5) and isinstance(decoded["s"], np.float32) and decoded["p"] == "text"
    str_keyed = msgpack.packb({"__ndarray__": True, "data": b"\x07\x00", "dtype": "<u2", "shape": [1]})
    assert unpack(str_keyed).tolist() == [7]
    with pytest.raises(TypeError, match="cannot send numpy dtype object"):
        pack(np.array([None]))


def test_resize_with_pad_keeps_aspect_and_centres_on_zeros():
    out = resize_with_pad(np.full((100, 200, 3), 200, np.uint8), 224, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert (out[:56] == 0).all() and (out[168:] == 0).all()
    assert (out[56:168] == 200).all()
    tall = resize_with_pad(np.full((300, 100, 3), 7, np.uint8), 224, 224)
    columns = np.flatnonzero(tall[112, :, 0])
    assert (columns[0], columns[-1]) == (75, 148)
    same = np.zeros((224, 224, 3), np.uint8)
    assert resize_with_pad(same, 224, 224) is same


def test_rotate_180_moves_the_top_left_corner_to_the_bottom_right():
    image = marked_image(slice(0, 1), slice(0, 1), (9, 9, 9), shape=(3, 4))
    rotated = rotate_180(image)
    assert tuple(rotated[2, 3]) == (9, 9, 9) and tuple(rotated[0, 0]) == (BACKGROUND,) * 3


def test_metadata_frame_is_read_on_connect():
    with OpenpiServer() as server:
        policy = client(server)
        assert policy.check_connection() == METADATA
        assert policy.metadata == METADATA
        assert server.connections == 1 and server.auth_headers == [None]
        policy.close()
        policy.close()


def test_request_keys_dtypes_shapes_state_and_prompt():
    with OpenpiServer() as server:
        policy = client(server)
        policy.act(observation(), {"instruction": INSTRUCTION})
        policy.close()
        (request,) = server.requests
        assert set(request) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
        assert request["prompt"] == INSTRUCTION
        for key in ("observation/image", "observation/wrist_image"):
            assert request[key].dtype == np.uint8 and request[key].shape == (224, 224, 3)
        state = request["observation/state"]
        assert state.dtype == np.float64 and state.shape == (8,)
        np.testing.assert_allclose(state, [0.1, -0.2, 0.9, 0.0, 0.0, math.pi / 2, 0.03, -0.03], atol=1e-12)


def test_images_are_rotated_then_padded():
    with OpenpiServer() as server:
        policy = client(server)
        policy.act(observation(), {"instruction": INSTRUCTION})
        policy.close()
        image, wrist = server.requests[0]["observation/image"], server.requests[0]["observation/wrist_image"]
        # 100 x 200 -> 112 x 224 content at rows 56..167; the raw top-left mark ends bottom-right.
        assert (image[:56] == 0).all() and (image[168:] == 0).all()
        assert tuple(image[163, 215]) == (255, 0, 0)
        assert tuple(image[60, 10]) == (BACKGROUND,) * 3
        # The raw bottom-left wrist mark ends top-right.
        assert tuple(wrist[60, 215]) == (0, 255, 0)
        assert tuple(wrist[163, 215]) == (BACKGROUND,) * 3


def test_chunks_execute_in_order_with_replanning_every_five_steps():
    with OpenpiServer() as server:
        policy = client(server)
        executed = [policy.act(observation(), {"instruction": INSTRUCTION}) for _ in range(12)]
        policy.close()
        assert [(int(a[0]), int(a[1])) for a in executed] == [(1, i) for i in range(5)] + [(2, i) for i in range(5)] + [
            (3, 0),
            (3, 1),
        ]
        assert all(a.dtype == np.float64 and a.shape == (7,) for a in executed)
        assert len(server.requests) == 3 and policy.queries == 3


def test_needs_images_exactly_on_the_steps_that_query_the_server():
    state_only = {k: v for k, v in observation().items() if not k.endswith("_image")}
    with OpenpiServer() as server:
        policy = client(server)
        needs = []
        for _ in range(12):
            needs.append(policy.needs_images())
            requests_before = len(server.requests)
            policy.act(observation() if needs[-1] else state_only, {"instruction": INSTRUCTION})
            assert len(server.requests) == requests_before + needs[-1]  # images read only when it said so
        policy.reset({"instruction": INSTRUCTION})
        assert policy.needs_images()
        policy.close()
    assert [i for i, need in enumerate(needs) if need] == [0, 5, 10]


def test_replan_steps_is_configurable_and_reset_drops_the_queue():
    with OpenpiServer() as server:
        policy = client(server, replan_steps=3)
        first = [policy.act(observation(), {"instruction": INSTRUCTION}) for _ in range(2)]
        policy.reset({"instruction": INSTRUCTION})
        after_reset = policy.act(observation(), {"instruction": INSTRUCTION})
        policy.close()
        assert [(int(a[0]), int(a[1])) for a in first] == [(1, 0), (1, 1)]
        assert (int(after_reset[0]), int(after_reset[1])) == (2, 0)


def test_dropped_connection_reconnects_rereads_metadata_and_resends():
    with OpenpiServer(behaviour=lambda n: "drop" if n == 2 else "chunk") as server:
        policy = client(server)
        executed = [policy.act(observation(), {"instruction": INSTRUCTION}) for _ in range(10)]
        policy.close()
        assert [int(a[0]) for a in executed] == [1] * 5 + [3] * 5
        assert server.connections == 2 and len(server.requests) == 3
        np.testing.assert_array_equal(server.requests[1]["observation/state"], server.requests[2]["observation/state"])
        assert policy.metadata == METADATA


def test_text_frame_raises_the_servers_error_and_the_next_query_reconnects():
    with OpenpiServer(behaviour=lambda n: "text" if n == 1 else "chunk") as server:
        policy = client(server)
        with pytest.raises(PolicyServerError, match=r"reported an error:\nTraceback .*\nKeyError: 'observation/image'"):
            policy.act(observation(), {"instruction": INSTRUCTION})
        action = policy.act(observation(), {"instruction": INSTRUCTION})
        policy.close()
        assert int(action[0]) == 2 and server.connections == 2


def test_api_key_is_sent_as_openpi_header(monkeypatch):
    with OpenpiServer(api_key="s3cret") as server:
        monkeypatch.setenv("AEGIS_TEST_OPENPI_KEY", "s3cret")
        policy = client(server, api_key_env="AEGIS_TEST_OPENPI_KEY")
        assert policy.check_connection() == METADATA
        policy.close()
        assert server.auth_headers == ["Api-Key s3cret"]


def test_wrong_or_missing_api_key_is_a_clear_error(monkeypatch):
    with OpenpiServer(api_key="s3cret") as server:
        with pytest.raises(PolicyServerError, match=r"rejected the websocket handshake .*401.*api_key_env"):
            client(server).check_connection()
        monkeypatch.delenv("AEGIS_UNSET_KEY_VAR", raising=False)
        message = r"api_key_env='AEGIS_UNSET_KEY_VAR' names an environment variable that is not set"
        with pytest.raises(ValueError, match=message):
            client(server, api_key_env="AEGIS_UNSET_KEY_VAR").check_connection()


def test_reply_timeout_is_retried_then_raised():
    with OpenpiServer(behaviour=lambda n: "slow") as server:
        policy = client(server, timeout_s=0.15, max_retries=1)
        with pytest.raises(PolicyServerTimeout, match=r"sent no reply within 0\.15 s \(1 retries\)"):
            policy.act(observation(), {"instruction": INSTRUCTION})
        policy.close()
        assert len(server.requests) == 2 and server.connections == 2


def test_dead_server_fails_within_the_deadline_naming_url_and_fix():
    port = closed_port()
    policy = Pi05Policy(host="127.0.0.1", port=port, connect_deadline_s=0.3, timeout_s=1.0)
    start = time.monotonic()
    pattern = rf"ws://127\.0\.0\.1:{port} within 0\.3 s .*serve_policy\.py --env LIBERO"
    with pytest.raises(PolicyServerUnreachable, match=pattern):
        policy.check_connection()
    assert 0.3 <= time.monotonic() - start < 1.5


def test_malformed_reply_shape_is_an_error():
    with OpenpiServer(horizon=3) as server:
        policy = client(server)
        with pytest.raises(PolicyServerError, match=r"shape \(3, 7\); expected \(H, 7\) with H >= replan_steps = 5"):
            policy.act(observation(), {"instruction": INSTRUCTION})
        policy.close()


def test_reply_without_actions_is_an_error():
    with OpenpiServer(behaviour=lambda n: "no_actions") as server:
        policy = client(server)
        with pytest.raises(PolicyServerError, match=r"replied without 'actions': \{'error': 'none'\}"):
            policy.act(observation(), {"instruction": INSTRUCTION})
        policy.close()


def test_bad_arguments_and_inputs_fail_fast():
    with pytest.raises(ValueError, match="replan_steps must be an integer >= 1; got 0"):
        Pi05Policy(replan_steps=0)
    with pytest.raises(ValueError, match="timeout_s must be a finite number > 0; got 0"):
        Pi05Policy(timeout_s=0)
    with pytest.raises(ValueError, match="host must be a non-empty"):
        Pi05Policy(host="")
    assert Pi05Policy(host="wss://example.org/policy", port=None).url == "wss://example.org/policy"
    policy = Pi05Policy()
    with pytest.raises(KeyError, match="info has no 'instruction'"):
        policy.build_request(observation(), {})
    obs = observation()
    obs["agentview_image"] = obs["agentview_image"].astype(np.float32)
    with pytest.raises(ValueError, match=r"obs\['agentview_image'\] must be an \(H, W, 3\) uint8 image"):
        policy.build_request(obs, {"instruction": INSTRUCTION})

