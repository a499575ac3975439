"""OpenVLA-OFT through its REST deploy server (``vla-scripts/deploy.py``).

Protocol: ``POST http://host:8777/act`` with a JSON body whose numpy arrays are encoded by the
``json_numpy`` package (``{"__numpy__": base64, "dtype": descr, "shape": [...]}``) and whose
keys are ``full_image``, ``wrist_image``, ``state`` and ``instruction``; the reply is the
JSON list of the chunk's actions (8 of shape (7,) for the LIBERO checkpoints), or the JSON
string ``"error"`` when the server failed (its traceback goes to the server's log).

Preprocessing and post-processing are OpenVLA-OFT's ``experiments/robot/libero/
run_libero_eval.py``: images rotated 180° and resized to 224 × 224 through a JPEG round trip
and Lanczos resampling, ``state`` = eef position, eef axis-angle, gripper qpos (8,); the
gripper output in [0, 1] (1 = open) becomes LIBERO's −1 open / +1 close by
``normalize_gripper_action(binarize=True)`` then ``invert_gripper_action``.
"""

from __future__ import annotations

from typing import Any

import json_numpy
import numpy as np
import requests

from aegis_gym.policies._remote import RemoteChunkedPolicy
from aegis_gym.policies.errors import PolicyServerError, PolicyServerTimeout, PolicyServerUnreachable
from aegis_gym.policies.preprocess import (
    AGENTVIEW_IMAGE,
    WRIST_IMAGE,
    camera_image,
    proprio_state,
    resize_jpeg_lanczos,
    rotate_180,
)
from aegis_gym.retry import RetryBudget

START_SERVER_HINT = (
    "start OpenVLA-OFT's `python vla-scripts/deploy.py --pretrained_checkpoint <LIBERO checkpoint> "
    "--num_images_in_input 2 --unnorm_key <suite>_no_noops` on the GPU machine, forward its port "
    "(`ssh -L <port>:localhost:8777 <gpu-host>`) and set policy.host / policy.port; full commands in docs/policies.md"
)


def gripper_to_libero(actions: np.ndarray) -> np.ndarray:
    """Map OpenVLA-OFT's gripper output (last column, 0 = close … 1 = open) to LIBERO's ±1.

    ``g ← 2g − 1``, binarised by ``sign`` (OFT's ``normalize_gripper_action(binarize=True)``),
    then negated (``invert_gripper_action``), giving −1 = open, +1 = close. Like OFT's, an
    output of exactly 0.5 maps to 0. The other columns are unchanged.

    Example:
        >>> gripper_to_libero(np.array([[0.1] * 6 + [0.9], [0.1] * 6 + [0.2]]))[:, 6].tolist()
        [-1.0, 1.0]
    """
    out = np.array(actions, dtype=np.float64)
    out[..., -1] = -np.sign(2.0 * out[..., -1] - 1.0)
    return out


class OpenVLAOFTPolicy(RemoteChunkedPolicy):
    """OpenVLA-OFT served by its ``deploy.py`` REST server.

    Nothing connects at construction: :meth:`check_connection` probes the server. A refused or
    dropped connection is retried with exponential backoff for ``connect_deadline_s`` seconds,
    then :class:`PolicyServerUnreachable` names the URL and how to start the server; a request
    that gets no reply within ``timeout_s`` is resent up to ``max_retries`` times, then
    :class:`PolicyServerTimeout`. An HTTP error status, the ``"error"`` reply or a JSON
    ``{"error": ...}`` raises :class:`PolicyServerError` with the server's text.

    Args:
        host: server host name, or a full ``http://`` / ``https://`` base URL.
        port: server port (deploy.py's default is 8777).
        replan_steps: actions executed from each chunk before the next query (OFT runs all 8).
        resize: side of the square images sent (the OFT LIBERO checkpoints use 224).
        timeout_s: seconds to wait for each reply.
        connect_deadline_s: seconds to keep retrying while the server cannot be reached.
        max_retries: how many times a timed-out request is resent.

    Example:
        >>> OpenVLAOFTPolicy(host="localhost", port=8777).url
        'http://localhost:8777/act'
    """

    def __init__(
        self,
        host: str = "localhost",
        port: int | None = 8777,
        replan_steps: int = 8,
        resize: int = 224,
        timeout_s: float = 60.0,
        connect_deadline_s: float = 60.0,
        max_retries: int = 2,
    ) -> None:
        super().__init__(host, replan_steps, resize, timeout_s, connect_deadline_s, max_retries)
        self.base_url = host.rstrip("/") if host.startswith(("http://", "https://")) else f"http://{host}"
        if port is not None:
            self.base_url += f":{int(port)}"
        self.url = f"{self.base_url}/act"
        self._session = requests.Session()

    def _unreachable(self, exc: Exception) -> PolicyServerUnreachable:
        return PolicyServerUnreachable(
            f"cannot reach the OpenVLA-OFT server at {self.url} within {self.connect_deadline_s:g} s "
            f"({type(exc).__name__}: {exc}); {START_SERVER_HINT}"
        )

    def check_connection(self) -> None:
        """Wait until the server answers HTTP at all (any status proves it is up).

        Raises:
            PolicyServerUnreachable: no answer within ``connect_deadline_s``.
        """
        budget = RetryBudget(self.connect_deadline_s, max_retries=0)
        while True:
            try:
                self._session.head(self.base_url + "/", timeout=self.timeout_s)
                return
            except requests.ConnectionError as exc:
                if not budget.wait_after_unreachable():
                    raise self._unreachable(exc) from exc

    def build_request(self, obs: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
        """The observation OpenVLA-OFT's LIBERO evaluation sends for ``obs``."""
        if "instruction" not in info:
            raise KeyError(f"info has no 'instruction'; keys present: {sorted(info)}")
        return {
            "full_image": resize_jpeg_lanczos(rotate_180(camera_image(obs, AGENTVIEW_IMAGE)), self.resize),
            "wrist_image": resize_jpeg_lanczos(rotate_180(camera_image(obs, WRIST_IMAGE)), self.resize),
            "state": proprio_state(obs),
            "instruction": str(info["instruction"]),
        }

    def _post(self, body: str) -> requests.Response:
        budget = RetryBudget(self.connect_deadline_s, self.max_retries)
        while True:
            try:
                return self._session.post(
                    self.url, data=body, headers={"Content-Type": "application/json"}, timeout=self.timeout_s
                )
            except requests.ReadTimeout as exc:
                if not budget.wait_after_failure():
                    raise PolicyServerTimeout(
                        f"OpenVLA-OFT server at {self.url} sent no reply within {self.timeout_s:g} s "
                        f"({self.max_retries} retries)"
                    ) from exc
            except requests.ConnectionError as exc:
                if not budget.wait_after_unreachable():
                    raise self._unreachable(exc) from exc

    def predict_chunk(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        response = self._post(json_numpy.dumps(self.build_request(obs, info)))
        if response.status_code >= 400:
            raise PolicyServerError(
                f"OpenVLA-OFT server at {self.url} answered HTTP {response.status_code}: {response.text[:2000]}"
            )
        try:
            reply = json_numpy.loads(response.text)
        except ValueError as exc:
            raise PolicyServerError(
                f"OpenVLA-OFT server at {self.url} replied with non-JSON: {response.text[:300]!r}"
            ) from exc
        if isinstance(reply, dict) and "error" in reply:
            raise PolicyServerError(f"OpenVLA-OFT server at {self.url} reported an error: {reply['error']}")
        if isinstance(reply, str):
            raise PolicyServerError(
                f"OpenVLA-OFT server at {self.url} answered {reply!r} (deploy.py logs the traceback on the server)"
            )
        try:
            actions = np.array(reply, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PolicyServerError(
                f"OpenVLA-OFT server at {self.url} replied with no action list: {reply!r:.300}"
            ) from exc
        if actions.ndim != 2 or actions.shape[1] != 7 or actions.shape[0] < self.replan_steps:
            raise PolicyServerError(
                f"OpenVLA-OFT server at {self.url} returned actions of shape {actions.shape}; expected (H, 7) "
                f"with H >= replan_steps = {self.replan_steps}"
            )
        return gripper_to_libero(actions)

    def close(self) -> None:
        self._session.close()
