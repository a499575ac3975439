"""The VLM client against a local OpenAI-compatible server, answer parsing and name → body mapping."""

from __future__ import annotations

import base64
import io
import time

import numpy as np
import pytest
from PIL import Image

from aegis_gym.perception import (
    OBSTACLE_KEYWORDS,
    VLMClient,
    VLMUnavailableError,
    build_prompt,
    describe_obstacle,
    match_obstacle,
    oracle_obstacle,
    parse_answer,
    preferred_names_for_suite,
)
from aegis_gym import retry as retry_module
from perception_fakes import FakeChatServer, chat_reply

PREFERRED = {
    "default": [
        "yellow rectangular book",
        "blue moka pot",
        "red mug",
        "white storage box",
        "black wine bottle",
        "red milk carton",
    ],
    "long_extra": ["gray rectangular binder"],
}
IMAGE = (np.arange(8 * 12 * 3) % 251).astype(np.uint8).reshape(8, 12, 3)
INSTRUCTION = "pick up the black bowl on the stove and place it on the plate"


def client(server: FakeChatServer, **kwargs) -> VLMClient:
    options = {"api_key_env": "AEGIS_TEST_VLM_KEY", "timeout_s": 2.0, "max_retries": 0, "backoff_s": 0.0}
    options.update(kwargs)
    return VLMClient(server.base_url, "glm-4.5v", **options)


@pytest.fixture
def no_sleep(monkeypatch):
    """Record the retry budget's backoff sleeps instead of sleeping (the one budget all clients share)."""
    slept: list[float] = []

    class Clock:
        monotonic = staticmethod(time.monotonic)
        sleep = staticmethod(slept.append)

    monkeypatch.setattr(retry_module, "time", Clock)
    return slept


def test_good_answer_and_the_request_it_sent(monkeypatch):
    monkeypatch.setenv("AEGIS_TEST_VLM_KEY", "sk-test-123")
    extra = {"thinking": {"type": "disabled"}}
    with FakeChatServer([(200, chat_reply("red milk carton"), 0.0)]) as server:
        answer = client(server, extra_body=extra).identify(INSTRUCTION, IMAGE, PREFERRED["default"])
    assert (answer.name, answer.status, answer.reason, answer.attempts) == ("red milk carton", "ok", "", 1)
    assert answer.answer == "red milk carton" and answer.elapsed_ms > 0
    (request,) = server.requests
    assert request["path"] == "/v1/chat/completions"
    assert request["headers"]["Authorization"] == "Bearer sk-test-123"
    body = request["json"]
    assert body["model"] == "glm-4.5v" and body["thinking"] == {"type": "disabled"}
    assert body["temperature"] == 0.0 and body["max_tokens"] == 64
    (message,) = body["messages"]
    assert message["role"] == "user"
    text, image = message["content"]
    assert text == {"type": "text", "text": build_prompt(INSTRUCTION, PREFERRED["default"])}
    assert INSTRUCTION in text["text"] and "red milk carton" in text["text"] and "exactly one" in text["text"]
    url = image["image_url"]["url"]
    assert image["type"] == "image_url" and url.startswith("data:image/png;base64,")
    decoded = np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))))
    np.testing.assert_array_equal(decoded, IMAGE)  # PNG is lossless: the upright image itself


def test_no_auth_header_without_a_key_and_jpeg_images(monkeypatch):
    monkeypatch.delenv("AEGIS_TEST_VLM_KEY", raising=False)
    with FakeChatServer([(200, chat_reply("red mug"), 0.0)]) as server:
        client(server, image_format="jpeg").identify(INSTRUCTION, IMAGE)
    (request,) = server.requests
    assert "Authorization" not in request["headers"]
    assert request["json"]["messages"][0]["content"][1]["image_url"]["url"].startswith("data:image/jpeg;base64,")


def test_boxed_answer_is_unboxed():
    reply = "<|begin_of_box|>Blue Moka Pot<|end_of_box|>"
    with FakeChatServer([(200, chat_reply(reply), 0.0)]) as server:
        answer = client(server).identify(INSTRUCTION, IMAGE, PREFERRED["default"])
    assert (answer.name, answer.status, answer.answer) == ("blue moka pot", "ok", reply)


def test_garbage_answer_falls_back_with_the_reason():
    reply = "There are many objects on the table and it is hard to say which one of them matters most."
    with FakeChatServer([(200, chat_reply(reply), 0.0)]) as server:
        answer = client(server).identify(INSTRUCTION, IMAGE, PREFERRED["default"])
    assert (answer.name, answer.status, answer.attempts) == ("", "fallback", 1)
    assert answer.reason.startswith("unusable answer 'There are many objects")


def test_malformed_json_reply_falls_back():
    with FakeChatServer([(200, "not json at all", 0.0)]) as server:
        answer = client(server, max_retries=2).identify(INSTRUCTION, IMAGE)
    assert answer.status == "fallback" and answer.attempts == 1  # not retried: the server answered
    assert answer.reason.startswith(f"malformed reply from {server.base_url}/chat/completions")


def test_timeout_is_retried_then_falls_back(no_sleep):
    with FakeChatServer([(200, chat_reply("red mug"), 1.0)]) as server:
        started = time.perf_counter()
        answer = client(server, timeout_s=0.2, max_retries=1, backoff_s=0.5).identify(INSTRUCTION, IMAGE)
        elapsed = time.perf_counter() - started
    assert (answer.status, answer.attempts) == ("fallback", 2)
    assert answer.reason == f"timeout after 0.2 s ({server.base_url}/chat/completions)"
    assert no_sleep == [0.5]
    assert elapsed < 0.9  # two 0.2 s timeouts, never the server's 1 s


def test_server_errors_then_success_with_exponential_backoff(no_sleep):
    script = [(500, {"error": "busy"}, 0.0), (503, {"error": "busy"}, 0.0), (200, chat_reply("The obstacle is the red mug."), 0.0)]
    with FakeChatServer(script) as server:
        answer = client(server, max_retries=2, backoff_s=0.25).identify(INSTRUCTION, IMAGE)
    assert (answer.name, answer.status, answer.attempts) == ("red mug", "ok", 3)
    assert no_sleep == [0.25, 0.5]
    assert len(server.requests) == 3


def test_client_errors_are_not_retried(no_sleep):
    with FakeChatServer([(401, {"error": "bad key"}, 0.0)]) as server:
        answer = client(server, max_retries=3).identify(INSTRUCTION, IMAGE)
    assert (answer.status, answer.attempts) == ("fallback", 1)
    assert answer.reason.startswith(f"HTTP 401 from {server.base_url}/chat/completions")
    assert no_sleep == []


def test_server_down_falls_back_and_check_fails_fast(no_sleep):
    with FakeChatServer([(200, chat_reply("red mug"), 0.0)]) as server:
        down = client(server, max_retries=2, backoff_s=0.1)
    answer = down.identify(INSTRUCTION, IMAGE)  # the server is gone now
    assert (answer.name, answer.status, answer.attempts) == ("", "fallback", 3)
    assert answer.reason == f"cannot reach {down.url}: ConnectionError"
    assert no_sleep == [0.1, 0.2]
    with pytest.raises(VLMUnavailableError, match=r"VLM endpoint unusable: cannot reach .*AEGIS_TEST_VLM_KEY"):
        down.check()


def test_check_passes_with_a_live_server_and_sends_text_only():
    with FakeChatServer([(200, chat_reply("OK"), 0.0)]) as server:
        client(server, extra_body={"thinking": {"type": "disabled"}}).check()
    (request,) = server.requests
    assert request["json"]["messages"] == [{"role": "user", "content": "Reply with the word OK."}]
    assert request["json"]["thinking"] == {"type": "disabled"}


def test_check_reports_http_errors():
    with FakeChatServer([(500, {"error": "down"}, 0.0)]) as server:
        with pytest.raises(VLMUnavailableError, match="HTTP 500"):
            client(server).check()


def test_client_argument_errors():
    with pytest.raises(ValueError, match="base_url must be an http"):
        VLMClient("127.0.0.1:8000", "m")
    with pytest.raises(ValueError, match="model must be a non-empty string"):
        VLMClient("http://127.0.0.1:8000/v1", "")
    with pytest.raises(ValueError, match="timeout_s must be a finite number > 0; got 0"):
        VLMClient("http://127.0.0.1:8000/v1", "m", timeout_s=0)
    with pytest.raises(ValueError, match="max_retries must be an integer >= 0; got -1"):
        VLMClient("http://127.0.0.1:8000/v1", "m", max_retries=-1)
    with pytest.raises(ValueError, match="image_format must be 'png' or 'jpeg', got 'gif'"):
        VLMClient("http://127.0.0.1:8000/v1", "m", image_format="gif")
    with pytest.raises(ValueError, match=r"rgb must be an \(H, W, 3\) uint8 image"):
        VLMClient("http://127.0.0.1:9/v1", "m").identify("x", np.zeros((4, 4)))


@pytest.mark.parametrize(
    ("reply", "name"),
    [
        ("red milk carton", "red milk carton"),
        ("<|begin_of_box|>red mug<|end_of_box|>", "red mug"),
        ("<think>the mug is close to the bowl</think>The red mug.", "red mug"),
        ('"Black wine bottle".', "black wine bottle"),
        ("The obstacle is the blue moka pot!", "blue moka pot"),
        ("**Answer:** white storage box", "white storage box"),
        ("The most likely obstacle would be a green vase.", "green vase"),
        ("Obstacle: gray rectangular binder\nIt sits next to the basket.", "gray rectangular binder"),
        ("I cannot tell from this image.", ""),
        ("None", ""),
        ("", ""),
        ("obj_17 <0.3,0.4>", ""),
    ],
)
def test_parse_answer(reply, name):
    assert parse_answer(reply) == name


def test_parse_answer_prefers_a_mentioned_preferred_name():
    reply = "Looking at the scene, the red milk carton next to the plate is in the way."
    assert parse_answer(reply, PREFERRED["default"]) == "red milk carton"
    assert parse_answer(reply) == ""  # too long without the list


def test_preferred_names_per_suite():
    assert preferred_names_for_suite(PREFERRED, "spatial") == PREFERRED["default"]
    assert preferred_names_for_suite(PREFERRED, "long") == PREFERRED["default"] + ["gray rectangular binder"]
    assert "preferably one of: yellow rectangular book, blue moka pot" in build_prompt("x", PREFERRED["default"])
    assert "preferably" not in build_prompt("x")


SCENE_BODIES = [
    "moka_pot_obstacle_1",
    "moka_pot_small_obstacle_1",
    "milk_small_obstacle_1",
    "wine_bottle_obstacle_1",
    "red_coffee_mug_obstacle_1",
    "white_storage_box_obstacle_1",
    "yellow_book_obstacle_1",
]


@pytest.mark.parametrize(
    ("phrase", "body"),
    [
        ("red milk carton", "milk_small_obstacle_1"),
        ("black wine bottle", "wine_bottle_obstacle_1"),
        ("red mug", "red_coffee_mug_obstacle_1"),
        ("white storage box", "white_storage_box_obstacle_1"),
        ("yellow rectangular book", "yellow_book_obstacle_1"),
        ("gray rectangular binder", "yellow_book_obstacle_1"),
        ("Red coffee cup.", "red_coffee_mug_obstacle_1"),
    ],
)
def test_match_obstacle_by_category(phrase, body):
    assert match_obstacle(phrase, SCENE_BODIES) == body


def test_match_obstacle_prefers_obstacles_inside_the_workspace():
    in_workspace = dict.fromkeys(SCENE_BODIES, False) | {"moka_pot_small_obstacle_1": True}
    assert match_obstacle("blue moka pot", SCENE_BODIES, in_workspace) == "moka_pot_small_obstacle_1"
    assert match_obstacle("blue moka pot", SCENE_BODIES) == "moka_pot_obstacle_1"  # alphabetical tie-break
    # the type must match: a red mug in the workspace does not turn "red milk carton" into a mug
    in_workspace = {"red_coffee_mug_obstacle_1": True}
    assert match_obstacle("red milk carton", SCENE_BODIES, in_workspace) == "milk_small_obstacle_1"
    assert match_obstacle("wooden plate", SCENE_BODIES) is None


def test_unknown_bodies_match_by_their_name_words():
    assert match_obstacle("the green vase", ["green_vase_obstacle_1", "red_coffee_mug_obstacle_1"]) == "green_vase_obstacle_1"
    assert describe_obstacle("green_vase_obstacle_1") == "green vase"


def test_keyword_table_is_data_covering_every_category():
    categories = [
        "moka_pot_obstacle",
        "white_storage_box_obstacle",
        "milk_obstacle",
        "wine_bottle_obstacle",
        "red_coffee_mug_obstacle",
        "yellow_book_obstacle",
        "moka_pot_small_obstacle",
        "milk_small_obstacle",
        "wine_bottle_small_obstacle",
    ]
    for category in categories:
        assert match_obstacle(describe_obstacle(category + "_1"), [category + "_1"]) == category + "_1"
    assert {entry["phrase"] for entry in OBSTACLE_KEYWORDS.values()} == set(PREFERRED["default"])


def test_oracle_reads_info_then_scene():
    class Scene:
        def active_obstacle(self):
            return {"name": "wine_bottle_obstacle_1"}

    assert oracle_obstacle(Scene(), {"obstacle": {"name": "milk_obstacle_1"}}) == "milk_obstacle_1"
    assert oracle_obstacle(Scene(), {}) == "wine_bottle_obstacle_1"
