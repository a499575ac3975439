"""π0.5 through openpi's websocket policy server (``scripts/serve_policy.py``).

Protocol (openpi's ``websocket_client_policy`` / ``websocket_policy_server``): the client opens
``ws://host:port`` (header ``Authorization: Api-Key <key>`` when a key is set), the server
first sends a msgpack metadata frame, then answers every msgpack request with a msgpack reply
holding ``"actions"`` (H, 7). Numpy arrays travel as msgpack maps
``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape}``. A text
frame instead of a reply is the server's traceback; the server closes the connection after it.

Preprocessing is openpi's ``examples/libero/main.py``: both images rotated 180° and
resized with padding to 224 × 224 uint8, ``observation/state`` = eef position, eef axis-angle,
gripper qpos (8,), ``prompt`` = the instruction; the first 5 actions of each chunk are executed.
"""

from __future__ import annotations

import os
from typing import Any

import msgpack
import numpy as np
import websockets.exceptions
import websockets.sync.client
import websockets.uri

from aegis_gym.errors import ConfigError
from aegis_gym.policies._remote import RemoteChunkedPolicy
from aegis_gym.policies.errors import PolicyServerError, PolicyServerTimeout, PolicyServerUnreachable
from aegis_gym.policies.preprocess import (
    AGENTVIEW_IMAGE,
    WRIST_IMAGE,
    camera_image,
    proprio_state,
    resize_with_pad,
    rotate_180,
)
from aegis_gym.retry import RetryBudget

START_SERVER_HINT = (
    "start openpi's server on the GPU machine (in the openpi repo: "
    "`uv run scripts/serve_policy.py --env LIBERO`), forward its port "
    "(`ssh -L <port>:localhost:8000 <gpu-host>`) and set policy.host / policy.port; see docs/policies.md"
)


def _encode_numpy(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in "VOc":
        raise TypeError(f"cannot send numpy dtype {obj.dtype} to an openpi server")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode_numpy(obj: dict) -> Any:
    if not any(tag in obj for tag in (b"__ndarray__", "__ndarray__", b"__npgeneric__", "__npgeneric__")):
        return obj
    fields = {key.decode() if isinstance(key, bytes) else key: value for key, value in obj.items()}
    if "__ndarray__" in fields:
        return np.ndarray(buffer=fields["data"], dtype=np.dtype(fields["dtype"]), shape=fields["shape"])
    return np.dtype(fields["dtype"]).type(fields["data"])


def pack(obj: Any) -> bytes:
    """msgpack-encode ``obj`` with numpy arrays as openpi's ``msgpack_numpy`` encodes them.

    Example:
        >>> bool(np.array_equal(unpack(pack({"a": np.arange(3)}))["a"], np.arange(3)))
        True
    """
    return msgpack.packb(obj, default=_encode_numpy)


def unpack(data: bytes) -> Any:
    """Decode a msgpack frame from an openpi server, numpy arrays included (read-only views)."""
    return msgpack.unpackb(data, object_hook=_decode_numpy)


class Pi05Policy(RemoteChunkedPolicy):
    """π0.5 (or any openpi policy) served by openpi's websocket server.

    Nothing connects at construction: :meth:`check_connection` (or the first :meth:`act`) opens
    the connection. A refused or unreachable server is retried with exponential backoff for
    ``connect_deadline_s`` seconds, then :class:`PolicyServerUnreachable` names the URL and how
    to start the server. A request whose connection drops or that gets no reply within
    ``timeout_s`` reconnects (re-reading the metadata) and is resent up to ``max_retries``
    times. A text frame from the server raises :class:`PolicyServerError` with its text.
    Keep-alive pings are off: openpi's server runs inference inside its event loop and cannot
    answer pings during a slow first (compiling) call; ``timeout_s`` detects a dead server, and
    closing waits at most 1 s for a busy server's closing handshake.

    Args:
        host: server host name, or a full ``ws://`` / ``wss://`` URL.
        port: server port (openpi's default is 8000).
        api_key_env: name of the environment variable holding the API key; ``None`` = no key.
        replan_steps: actions executed from each chunk before the next query.
        resize: side of the square images sent (pi05_libero was trained on 224).
        timeout_s: seconds to wait for the handshake, the metadata and each reply.
        connect_deadline_s: seconds to keep retrying while the server cannot be reached.
        max_retries: how many times a request is resent after a dropped connection or timeout.

    Example:
        >>> policy = Pi05Policy(host="localhost", port=8000)
        >>> policy.url
        'ws://localhost:8000'
    """

    def __init__(
        self,
        host: str = "localhost",
        port: int | None = 8000,
        api_key_env: str | None = None,
        replan_steps: int = 5,
        resize: int = 224,
        timeout_s: float = 60.0,
        connect_deadline_s: float = 60.0,
        max_retries: int = 2,
    ) -> None:
        super().__init__(host, replan_steps, resize, timeout_s, connect_deadline_s, max_retries)
        self.url = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None:
            self.url += f":{int(port)}"
        try:
            websockets.uri.parse_uri(self.url)
        except websockets.exceptions.InvalidURI as exc:
            raise ConfigError(f"host={host!r}, port={port!r} do not form a websocket URL: {exc}") from exc
        self.api_key_env = api_key_env
        self.metadata: dict[str, Any] | None = None
        self._ws: websockets.sync.client.ClientConnection | None = None

    def _headers(self) -> dict[str, str] | None:
        if self.api_key_env is None:
            return None
        key = os.environ.get(self.api_key_env)
        if not key:
            raise ConfigError(f"api_key_env={self.api_key_env!r} names an environment variable that is not set")
        return {"Authorization": f"Api-Key {key}"}

    def _open(self) -> None:
        ws = websockets.sync.client.connect(
            self.url,
            compression=None,
            max_size=None,
            additional_headers=self._headers(),
            open_timeout=self.timeout_s,
            ping_interval=None,
            close_timeout=1.0,
        )
        try:
            frame = ws.recv(timeout=self.timeout_s)
        except BaseException:
            ws.close()
            raise
        if isinstance(frame, str):
            ws.close()
            raise PolicyServerError(f"openpi server at {self.url} sent an error instead of its metadata:\n{frame}")
        self._ws, self.metadata = ws, unpack(frame)

    def _drop(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def check_connection(self) -> dict[str, Any]:
        """Connect now if not connected, and return the server's metadata.

        Raises:
            PolicyServerUnreachable: no connection within ``connect_deadline_s``.
            PolicyServerError: the server rejected the handshake (e.g. a wrong API key).
        """
        if self._ws is not None:
            return self.metadata
        budget = RetryBudget(self.connect_deadline_s, max_retries=0)
        while True:
            try:
                self._open()
                return self.metadata
            except websockets.exceptions.InvalidHandshake as exc:
                raise PolicyServerError(
                    f"openpi server at {self.url} rejected the websocket handshake ({exc}); "
                    f"if it needs an API key, set the variable named by policy.api_key_env"
                ) from exc
            except (OSError, websockets.exceptions.ConnectionClosed) as exc:
                if not budget.wait_after_unreachable():
                    raise PolicyServerUnreachable(
                        f"cannot reach the openpi policy server at {self.url} within "
                        f"{self.connect_deadline_s:g} s ({type(exc).__name__}: {exc}); {START_SERVER_HINT}"
                    ) from exc

    def _image(self, obs: dict[str, Any], key: str) -> np.ndarray:
        return resize_with_pad(rotate_180(camera_image(obs, key)), self.resize, self.resize)

    def build_request(self, obs: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
        """The request openpi's LIBERO example sends for this observation."""
        if "instruction" not in info:
            raise KeyError(f"info has no 'instruction' (the prompt); keys present: {sorted(info)}")
        return {
            "observation/image": self._image(obs, AGENTVIEW_IMAGE),
            "observation/wrist_image": self._image(obs, WRIST_IMAGE),
            "observation/state": proprio_state(obs),
            "prompt": str(info["instruction"]),
        }

    def _exchange(self, payload: bytes) -> bytes | str:
        budget = RetryBudget(self.connect_deadline_s, self.max_retries)
        while True:
            self.check_connection()
            try:
                self._ws.send(payload)
                return self._ws.recv(timeout=self.timeout_s)
            except (OSError, websockets.exceptions.ConnectionClosed) as exc:
                self._drop()
                if budget.wait_after_failure():
                    continue
                if isinstance(exc, TimeoutError):
                    raise PolicyServerTimeout(
                        f"openpi server at {self.url} sent no reply within {self.timeout_s:g} s "
                        f"({self.max_retries} retries)"
                    ) from exc
                raise PolicyServerError(
                    f"connection to the openpi server at {self.url} dropped during a request "
                    f"({self.max_retries} retries): {exc}"
                ) from exc

    def predict_chunk(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        reply = self._exchange(pack(self.build_request(obs, info)))
        if isinstance(reply, str):
            self._drop()
            raise PolicyServerError(f"openpi server at {self.url} reported an error:\n{reply}")
        decoded = unpack(reply)
        actions = decoded.get("actions") if isinstance(decoded, dict) else None
        if actions is None:
            raise PolicyServerError(f"openpi server at {self.url} replied without 'actions': {decoded!r:.300}")
        actions = np.array(actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != 7 or actions.shape[0] < self.replan_steps:
            raise PolicyServerError(
                f"openpi server at {self.url} returned actions of shape {actions.shape}; expected (H, 7) "
                f"with H >= replan_steps = {self.replan_steps}"
            )
        return actions

    def close(self) -> None:
        self._drop()
