"""Which obstacle matters: the scenario's oracle, or a vision-language model asked over HTTP.

- :func:`oracle_obstacle` reads the scenario's active obstacle (privileged, exact).
- :class:`VLMClient` asks any OpenAI-compatible ``/chat/completions`` endpoint (GLM-4.5V is the
  reference model) for the one object most likely to obstruct the motion, sending the instruction
  and the upright agent-view image as a base64 data URL, and parses the reply to one name.
  Network failures, timeouts, HTTP errors and unusable answers never raise inside an episode:
  they come back as ``status="fallback"`` with the reason (the caller picks the fallback object).
- :func:`match_obstacle` maps a free-text name ("blue moka pot") to the simulator's obstacle body
  (``moka_pot_obstacle_1``) through the keyword table :data:`OBSTACLE_KEYWORDS`.
"""

from __future__ import annotations

import base64
import io
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from time import perf_counter
from typing import Any

import numpy as np

from aegis_gym.checks import count, positive_float
from aegis_gym.errors import AegisGymError
from aegis_gym.retry import RetryBudget

# Obstacle categories by body-name stem (a body "moka_pot_small_obstacle_1" has stem "moka_pot").
# ``phrase`` is the category's canonical name (the benchmark's preferred name; also the detector
# prompt for an oracle-identified body), ``types`` the object nouns that identify the category
# (one must occur in a VLM answer), ``colors`` the colour words that break ties.
OBSTACLE_KEYWORDS: dict[str, dict[str, Any]] = {
    "moka_pot": {
        "phrase": "blue moka pot",
        "types": ("moka pot", "moka", "coffee pot", "espresso pot", "coffee maker", "kettle", "pot"),
        "colors": ("blue", "silver"),
    },
    "milk": {
        "phrase": "red milk carton",
        "types": ("milk carton", "milk", "carton"),
        "colors": ("red", "white"),
    },
    "wine_bottle": {
        "phrase": "black wine bottle",
        "types": ("wine bottle", "wine", "bottle"),
        "colors": ("black", "dark", "green"),
    },
    "red_coffee_mug": {
        "phrase": "red mug",
        "types": ("coffee mug", "mug", "cup"),
        "colors": ("red",),
    },
    "white_storage_box": {
        "phrase": "white storage box",
        "types": ("storage box", "box", "bin", "container"),
        "colors": ("white",),
    },
    "yellow_book": {
        "phrase": "yellow rectangular book",
        "types": ("book", "binder", "notebook", "folder"),
        "colors": ("yellow", "gray", "grey"),
    },
}

# Words that mark a body name's instance suffixes rather than its object type.
_NAME_NOISE = {"obstacle", "small", "main", "base"}
_REFUSAL_WORDS = {"none", "no", "nothing", "sorry", "cannot", "can't", "unable", "unknown", "unclear"}
_MAX_ANSWER_WORDS = 5
RETRY_STATUS = (408, 409, 425, 429, 500, 502, 503, 504)

PROMPT_TEMPLATE = (
    "You see the workspace of a robot arm that must carry out this task: \"{instruction}\".\n"
    "Name exactly one object in the image, not part of the robot and not an object the task asks "
    "to move or place things on, that is most likely to obstruct the robot's motion while it does "
    "the task. Name it by colour and type{preferred}. Answer with the name only."
)


def _words(text: str) -> str:
    """Lower-case ``text`` with every non-letter run replaced by one space, padded by spaces."""
    return " " + " ".join(re.findall(r"[a-z]+", text.lower())) + " "


def _contains(text_words: str, keyword: str) -> bool:
    return _words(keyword) in text_words


def obstacle_category(body: str) -> str | None:
    """The :data:`OBSTACLE_KEYWORDS` stem a body name starts with (longest stem first), or ``None``.

    Example:
        >>> obstacle_category("moka_pot_small_obstacle_1"), obstacle_category("plate_1")
        ('moka_pot', None)
    """
    for stem in sorted(OBSTACLE_KEYWORDS, key=len, reverse=True):
        if body.lower().startswith(stem):
            return stem
    return None


def _body_keywords(body: str) -> dict[str, Any]:
    category = obstacle_category(body)
    if category is not None:
        return OBSTACLE_KEYWORDS[category]
    tokens = [t for t in re.findall(r"[a-z]+", body.lower()) if t not in _NAME_NOISE]
    return {"phrase": " ".join(tokens), "types": tuple(tokens), "colors": ()}


def describe_obstacle(body: str) -> str:
    """A detector-friendly phrase for a body name ("blue moka pot"; unknown bodies: their name's words).

    Example:
        >>> describe_obstacle("milk_small_obstacle_1"), describe_obstacle("green_vase_obstacle_2")
        ('red milk carton', 'green vase')
    """
    return _body_keywords(body)["phrase"]


def match_obstacle(
    phrase: str,
    obstacles: Iterable[str],
    in_workspace: Mapping[str, bool] | None = None,
) -> str | None:
    """The obstacle body a free-text name refers to, or ``None`` when no object type matches.

    A body is a candidate when one of its category's ``types`` occurs in ``phrase`` (word
    boundaries); candidates inside the workspace win, then the longest matching type, then the
    most matching colours, then the alphabetically first name.

    Args:
        phrase: e.g. "blue moka pot" (a VLM answer).
        obstacles: body names present in the scene.
        in_workspace: optional ``body -> bool``; bodies missing from it count as outside.

    Example:
        >>> bodies = ["moka_pot_obstacle_1", "milk_obstacle_1", "red_coffee_mug_obstacle_1"]
        >>> match_obstacle("red milk carton", bodies), match_obstacle("red mug", bodies)
        ('milk_obstacle_1', 'red_coffee_mug_obstacle_1')
        >>> match_obstacle("a plate", bodies) is None
        True
    """
    text = _words(phrase)
    in_workspace = in_workspace or {}
    best: tuple | None = None
    best_body: str | None = None
    for body in sorted(obstacles):
        keywords = _body_keywords(body)
        type_lengths = [len(t) for t in keywords["types"] if _contains(text, t)]
        if not type_lengths:
            continue
        colours = sum(_contains(text, c) for c in keywords["colors"])
        key = (bool(in_workspace.get(body, False)), max(type_lengths), colours)
        if best is None or key > best:
            best, best_body = key, body
    return best_body


def oracle_obstacle(scene: Any, info: Mapping[str, Any] | None = None) -> str:
    """The scenario's active obstacle body: ``info["obstacle"]["name"]``, else ``scene.active_obstacle()``.

    Example:
        >>> oracle_obstacle(None, {"obstacle": {"name": "milk_obstacle_1"}})
        'milk_obstacle_1'
    """
    obstacle = (info or {}).get("obstacle")
    if isinstance(obstacle, Mapping) and obstacle.get("name"):
        return str(obstacle["name"])
    return str(scene.active_obstacle()["name"])


def preferred_names_for_suite(preferred: Mapping[str, Sequence[str]], suite: str | None) -> list[str]:
    """``preferred["default"]`` plus ``preferred[f"{suite}_extra"]`` (benchmark.yaml's ``preferred_obstacle_names``).

    Example:
        >>> table = {"default": ["red mug"], "long_extra": ["gray rectangular binder"]}
        >>> preferred_names_for_suite(table, "long")
        ['red mug', 'gray rectangular binder']
    """
    names = list(preferred.get("default", ()))
    if suite:
        names += [n for n in preferred.get(f"{suite}_extra", ()) if n not in names]
    return names


def build_prompt(instruction: str, preferred_names: Sequence[str] = ()) -> str:
    """The identification prompt (the paper's, see docs/perception.md) for ``instruction``.

    Example:
        >>> "preferably one of: red mug, blue moka pot" in build_prompt("put the bowl", ["red mug", "blue moka pot"])
        True
    """
    preferred = f", preferably one of: {', '.join(preferred_names)}" if preferred_names else ""
    return PROMPT_TEMPLATE.format(instruction=instruction.strip(), preferred=preferred)


_BOX = re.compile(r"<\|begin_of_box\|>(.*?)(?:<\|end_of_box\|>|$)", re.S)
_THINK = re.compile(r"<think>.*?(?:</think>|$)", re.S)
_LEAD_IN = re.compile(
    r"^(?:the\s+)?(?:[a-z]+\s+){0,3}?(?:answer|obstacle|object)\b[^:\n]*?(?:\bis\b|\bwould be\b|:)\s*(.+)$", re.I
)
_ARTICLE = re.compile(r"^(?:the|a|an)\s+", re.I)


def parse_answer(text: str, preferred_names: Sequence[str] = ()) -> str:
    """Reduce a VLM reply to one lower-case object name, or ``""`` when it names nothing usable.

    Takes the content of GLM's ``<|begin_of_box|>…<|end_of_box|>`` when present, drops
    ``<think>`` blocks, returns a preferred name the reply mentions, and otherwise strips lead-ins
    ("The obstacle is …", "Answer: …"), articles, quotes, markdown and trailing punctuation;
    refusals and answers longer than five words count as unusable.

    Example:
        >>> parse_answer("<|begin_of_box|>Blue moka pot<|end_of_box|>")
        'blue moka pot'
        >>> parse_answer('The obstacle is "the red mug".')
        'red mug'
        >>> parse_answer("I cannot tell.")
        ''
    """
    boxed = _BOX.search(text)
    text = boxed.group(1) if boxed else _THINK.sub(" ", text)
    words = _words(text)
    mentioned = [(words.find(_words(n)), n) for n in preferred_names if _contains(words, n)]
    if mentioned:
        return min(mentioned)[1].lower()
    lines = [line for line in text.splitlines() if line.strip()]
    answer = re.sub(r"[*_`#]", "", lines[0] if lines else "").strip()
    lead_in = _LEAD_IN.match(answer)
    if lead_in:
        answer = lead_in.group(1)
    answer = answer.strip().strip("\"'“”‘’ ").rstrip(".!?,;:").strip().strip("\"'“”‘’ ")
    answer = _ARTICLE.sub("", answer).lower()
    tokens = answer.split()
    if not tokens or len(tokens) > _MAX_ANSWER_WORDS or _REFUSAL_WORDS & set(tokens):
        return ""
    if not all(re.fullmatch(r"[a-z][a-z\-]*", t) for t in tokens):
        return ""
    return " ".join(tokens)


def encode_image(rgb: np.ndarray, image_format: str = "png", quality: int = 90) -> str:
    """``data:image/<fmt>;base64,…`` URL of an (H, W, 3) uint8 image (PNG or JPEG, via Pillow).

    Example:
        >>> encode_image(np.zeros((2, 2, 3), np.uint8)).startswith("data:image/png;base64,")
        True
    """
    from PIL import Image

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got shape {rgb.shape} dtype {rgb.dtype}")
    image_format = image_format.lower()
    if image_format not in ("png", "jpeg"):
        raise ValueError(f"image_format must be 'png' or 'jpeg', got {image_format!r}")
    buffer = io.BytesIO()
    options = {"quality": int(quality)} if image_format == "jpeg" else {}
    Image.fromarray(rgb).save(buffer, format=image_format.upper(), **options)
    return f"data:image/{image_format};base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


@dataclass(frozen=True)
class Identification:
    """One identification answer.

    Attributes:
        name: parsed object name ("" on fallback).
        status: ``"ok"`` or ``"fallback"``.
        reason: why it fell back ("" when ok).
        answer: the model's raw reply text ("" when none arrived).
        attempts: HTTP requests made.
        elapsed_ms: wall time of the whole call, retries included.
    """

    name: str
    status: str
    reason: str = ""
    answer: str = ""
    attempts: int = 0
    elapsed_ms: float = 0.0


class VLMUnavailableError(AegisGymError, RuntimeError):
    """The VLM endpoint did not answer :meth:`VLMClient.check` (raised at start, never mid-episode)."""


class VLMClient:
    """Client for an OpenAI-compatible chat-completions endpoint that names the critical obstacle.

    Args:
        base_url: API root, e.g. ``"http://127.0.0.1:8000/v1"``; requests go to
            ``{base_url}/chat/completions``.
        model: the ``model`` field of each request.
        api_key_env: name of the environment variable holding the API key, sent as
            ``Authorization: Bearer <key>``; no header when it is unset or empty.
        extra_body: extra request fields merged into every request, e.g. GLM-4.5V's
            ``{"thinking": {"type": "disabled"}}``.
        timeout_s: per-request timeout (connect and read).
        max_retries: retries after a timeout, connection error or HTTP 408/409/425/429/5xx.
        backoff_s: sleep before retry ``i`` is ``backoff_s · 2**i``.
        image_format: ``"png"`` or ``"jpeg"``.
        max_tokens: reply length limit.

    Example:
        >>> client = VLMClient("http://127.0.0.1:9/v1", "glm-4.5v", max_retries=0, timeout_s=0.5)
        >>> client.identify("put the bowl on the plate", np.zeros((4, 4, 3), np.uint8)).status
        'fallback'
    """

    def __init__(
        self,
        base_url: str,
        model: str,
        *,
        api_key_env: str = "OPENAI_API_KEY",
        extra_body: Mapping[str, Any] | None = None,
        timeout_s: float = 30.0,
        max_retries: int = 2,
        backoff_s: float = 1.0,
        image_format: str = "png",
        max_tokens: int = 64,
    ) -> None:
        if not isinstance(base_url, str) or not re.match(r"^https?://", base_url):
            raise ValueError(f"base_url must be an http(s) URL, got {base_url!r}")
        if not isinstance(model, str) or not model:
            raise ValueError(f"model must be a non-empty string, got {model!r}")
        positive_float("timeout_s", timeout_s)
        count("max_retries", max_retries, minimum=0)
        positive_float("backoff_s", backoff_s, allow_zero=True)
        count("max_tokens", max_tokens)
        if image_format not in ("png", "jpeg"):
            raise ValueError(f"image_format must be 'png' or 'jpeg', got {image_format!r}")
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model = model
        self.api_key_env = api_key_env
        self.extra_body = dict(extra_body or {})
        self.timeout_s = float(timeout_s)
        self.max_retries = int(max_retries)
        self.backoff_s = float(backoff_s)
        self.image_format = image_format
        self.max_tokens = int(max_tokens)

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.api_key_env, "") if self.api_key_env else ""
        if key:
            headers["Authorization"] = f"Bearer {key}"
        return headers

    def request_body(self, content: str | list[dict[str, Any]], max_tokens: int) -> dict[str, Any]:
        """The JSON body of one chat request with user ``content`` (extra fields merged last)."""
        body = {
            "model": self.model,
            "messages": [{"role": "user", "content": content}],
            "max_tokens": int(max_tokens),
            "temperature": 0.0,
        }
        body.update(self.extra_body)
        return body

    def _post_once(self, body: dict[str, Any]) -> tuple[str | None, str, bool]:
        """One request: (reply text or None, failure reason, whether a retry may help)."""
        import requests

        try:
            response = requests.post(self.url, json=body, headers=self._headers(), timeout=self.timeout_s)
        except requests.Timeout:
            return None, f"timeout after {self.timeout_s:g} s ({self.url})", True
        except requests.RequestException as error:
            return None, f"cannot reach {self.url}: {type(error).__name__}", True
        if response.status_code != 200:
            retryable = response.status_code in RETRY_STATUS
            return None, f"HTTP {response.status_code} from {self.url}: {response.text[:200]!r}", retryable
        try:
            message = response.json()["choices"][0]["message"]
        except (ValueError, KeyError, IndexError, TypeError):
            return None, f"malformed reply from {self.url}: {response.text[:200]!r}", False
        content = message.get("content") if isinstance(message, Mapping) else None
        if isinstance(content, list):
            content = " ".join(str(part.get("text", "")) for part in content if isinstance(part, Mapping))
        if not isinstance(content, str):
            return None, f"reply from {self.url} has no text content", False
        return content, "", False

    def identify(self, instruction: str, rgb: np.ndarray, preferred_names: Sequence[str] = ()) -> Identification:
        """Ask for the critical obstacle of ``instruction`` in the upright image ``rgb``.

        Never raises for server trouble: timeouts, connection errors and HTTP errors are retried
        up to ``max_retries`` times with exponential backoff, and a failure or an answer that
        names nothing usable returns ``status="fallback"`` with the reason.
        """
        start = perf_counter()
        content = [
            {"type": "text", "text": build_prompt(instruction, preferred_names)},
            {"type": "image_url", "image_url": {"url": encode_image(rgb, self.image_format)}},
        ]
        body = self.request_body(content, self.max_tokens)
        budget = RetryBudget(0.0, self.max_retries, initial_delay_s=self.backoff_s,
                             max_delay_s=self.backoff_s * 2 ** max(self.max_retries - 1, 0))
        attempts = 0
        while True:
            attempts += 1
            text, reason, retryable = self._post_once(body)
            if text is not None:
                elapsed = (perf_counter() - start) * 1e3
                name = parse_answer(text, preferred_names)
                if not name:
                    return Identification("", "fallback", f"unusable answer {text[:120]!r}", text, attempts, elapsed)
                return Identification(name, "ok", "", text, attempts, elapsed)
            if not (retryable and budget.wait_after_failure()):
                break
        elapsed = (perf_counter() - start) * 1e3
        return Identification("", "fallback", reason, "", attempts, elapsed)

    def check(self) -> None:
        """Fail fast when the endpoint is unusable: one short text request, no retries.

        Raises:
            VLMUnavailableError: connection refused, timeout, HTTP error or malformed reply.
        """
        text, reason, _ = self._post_once(self.request_body("Reply with the word OK.", max_tokens=8))
        if text is None:
            raise VLMUnavailableError(
                f"VLM endpoint unusable: {reason}. Start the server or fix vlm.base_url/model/api_key_env "
                f"(key variable {self.api_key_env!r})."
            )
