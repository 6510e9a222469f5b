"""The labelling page (``--oracle web``): its HTTP API, the labels it writes, and a real browser.

The server-level tests drive a :class:`WebOracle` through the online loop's own
:class:`Labeller` (the code that writes ``labels.jsonl``) from a thread, as ``run_online`` does,
and answer with an HTTP client. The browser test runs a tiny online run and labels three episodes
by key presses in headless Chromium; it is skipped, saying why, where Chromium, its driver or
selenium is missing (``make browser-deps`` installs them).
"""

from __future__ import annotations

import http.client
import json
import os
import pathlib
import re
import shutil
import socket
import threading
import time

import numpy as np
import pytest

from tljax.agents.online_config import OnlineConfig
from tljax.agents.online_labels import Labeller
from tljax.agents.online_loop import HostState, run_online
from tljax.feedback import Episode, LabelsWriter, WebOracle, read_labels
from tljax.feedback import labels as labels_module
from tljax.feedback.web import TOKEN_HEADER

REPO = pathlib.Path(__file__).resolve().parents[1]
LETTER_SHIELD = str(REPO / "pretrained" / "letter-shield")
LETTERS = "abcdefgh"
TRACES = ["ab", "c", "cad", "", "bd", "abcd"]
# The online tests' small Letter config (tests/test_online.py): all 16 envs end together at the
# 64-step limit, every 4 chunks.
LETTER = OnlineConfig(
    num_envs=16, chunk_iterations=16, max_episode_steps=64, buffer_capacity=4096,
    epsilon_decay_iterations=256, refit_every=32, episodes=16,
)  # fmt: skip


class Client:
    """An HTTP client of one labelling page; ``token`` is read from the page as a browser would."""

    def __init__(self, port: int):
        self.port = port
        page = self.get("/")[1].decode()
        self.token = re.search(r'name="tljax-token" content="([^"]+)"', page).group(1)

    def request(self, method: str, path: str, body: bytes | None = None,
                headers: dict[str, str] | None = None) -> tuple[int, bytes, str]:
        """``(status, body, content type)`` of one request."""
        connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        try:
            connection.request(method, path, body=body, headers=headers or {})
            response = connection.getresponse()
            return response.status, response.read(), response.getheader("Content-Type", "")
        finally:
            connection.close()

    def get(self, path: str) -> tuple[int, bytes, str]:
        return self.request("GET", path)

    def answer(self, episode, label, token: str | None = None,
               extra: dict[str, str] | None = None, raw: bytes | None = None) -> tuple[int, dict]:
        """POSTs one answer; ``(status, JSON body)``."""
        headers = {"Content-Type": "application/json", TOKEN_HEADER: token or self.token}
        headers.update(extra or {})
        body = raw if raw is not None else json.dumps({"episode": episode, "label": label}).encode()
        status, data, _ = self.request("POST", "/api/label", body, headers)
        return status, json.loads(data)

    def state(self) -> dict:
        status, data, _ = self.get("/api/state")
        assert status == 200
        return json.loads(data)

    def wait_pending(self, episode: int, timeout_s: float = 120.0) -> dict:
        """The page's state once ``episode`` is the one waiting."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            current = self.state()
            if current["pending"] is not None and current["pending"]["episode"] == episode:
                return current
            time.sleep(0.02)
        raise AssertionError(f"episode {episode} never waited for a label")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_listening(port: int, runner: threading.Thread, timeout_s: float = 180.0) -> None:
    """Returns once the run in ``runner`` serves its page (after it has loaded the shield)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            assert runner.is_alive() and time.monotonic() < deadline, "the page never came up"
            time.sleep(0.1)


def frames(trace: str) -> list[np.ndarray]:
    """Three small frames, so that the page has a GIF to serve."""
    return [np.full((16, 16, 3), 40 * k, np.uint8) for k in range(3)]


@pytest.fixture
def page(tmp_path):
    """A web oracle fed the episodes of TRACES by the online loop's Labeller in a thread.

    Yields ``(oracle, its client, labels path, thread results)``; the results list gets each
    episode's ``(asked, label text)`` as the Labeller returns it.
    """
    oracle = WebOracle(port=0, announce=False)
    path = tmp_path / "labels.jsonl"
    writer = LabelsWriter(path)
    labeller = Labeller(OnlineConfig(), oracle, [], 0, LETTERS, writer)
    host, results = HostState(), []

    def loop() -> None:
        for e, trace in enumerate(TRACES):
            episode = Episode(e, trace, picture=lambda: "S*E", env_return=0.5,
                              frames=lambda trace=trace: frames(trace))  # fmt: skip
            try:
                results.append(labeller.label(episode, host, may_ask=True))
            except EOFError:
                return

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    yield oracle, Client(oracle.port), path, results
    oracle.close()
    thread.join(timeout=10)
    writer.close()


def test_answers_are_on_disk_in_order_when_the_request_returns(page, monkeypatch):
    oracle, client, path, results = page
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(labels_module.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    given = ["safe", "unsafe", "skip", "safe"]
    for e, label in enumerate(given):
        shown = client.wait_pending(e)["pending"]
        assert shown["trace"] == TRACES[e] and shown["picture"] == "S*E" and shown["has_frames"]
        status, body = client.answer(e, label)
        assert status == 200, body
        assert body["recorded"] == {"episode": e, "trace": TRACES[e], "label": label}
        # The 200 came after the write and its fsync: the line is already in the file.
        records = read_labels(path, LETTERS)
        assert len(records) == e + 1 and len(synced) == e + 1
    assert [(r.episode, r.trace, r.label, r.source) for r in read_labels(path)] == [
        (0, "ab", True, "person"), (1, "c", False, "person"), (2, "cad", None, "person"),
        (3, "", True, "person"),
    ]  # fmt: skip
    assert results == [(True, "1"), (True, "0"), (True, ""), (True, "1")]
    current = client.wait_pending(4)
    assert current["answered"] == 4
    assert [r["episode"] for r in current["recent"]] == [3, 2, 1, 0]


def test_a_replayed_or_stale_answer_is_refused_and_the_file_is_unchanged(page):
    oracle, client, path, _ = page
    client.wait_pending(0)
    assert client.answer(0, "safe")[0] == 200
    client.wait_pending(1)
    before = path.read_bytes()
    status, body = client.answer(0, "unsafe")  # a replay, or a second tab behind
    assert status == 409 and "episode 0 was already answered (safe)" in body["error"]
    status, body = client.answer(5, "safe")  # not shown yet
    assert status == 409 and "episode 5 is not waiting for a label (waiting: 1)" in body["error"]
    assert path.read_bytes() == before
    assert client.state()["pending"]["episode"] == 1


@pytest.mark.parametrize(
    ("raw", "status", "message"),
    [
        (b"not json", 400, "JSON object"),
        (b"[1, 2]", 400, "JSON object"),
        (b'{"label": "safe"}', 400, "field 'episode'"),
        (b'{"episode": true, "label": "safe"}', 400, "field 'episode'"),
        (b'{"episode": -1, "label": "safe"}', 400, "field 'episode'"),
        (b'{"episode": 0, "label": "maybe"}', 400, "field 'label'"),
        (b'{"episode": 0, "label": true}', 400, "field 'label'"),
        (b"{" + b" " * 5000 + b"}", 413, "bytes"),
    ],
)
def test_a_malformed_answer_is_a_400_naming_the_problem(page, raw, status, message):
    oracle, client, path, _ = page
    client.wait_pending(0)
    got, body = client.answer(None, None, raw=raw)
    assert got == status and message in body["error"], body
    assert not path.exists() or path.read_bytes() == b""
    assert client.state()["pending"]["episode"] == 0  # still waiting


def test_an_answer_without_the_page_token_or_from_another_host_is_a_403(page):
    oracle, client, path, _ = page
    client.wait_pending(0)
    status, body = client.answer(0, "safe", token="guess")
    assert status == 403 and TOKEN_HEADER in body["error"]
    status, body = client.answer(0, "safe", extra={"Host": "evil.example:80"})
    assert status == 403 and "Host" in body["error"]
    assert not path.exists() or path.read_bytes() == b""
    assert oracle.token in client.get("/")[1].decode()  # the page carries it


def test_the_page_needs_no_internet(page):
    _, client, _, _ = page
    status, body, kind = client.get("/")
    text = body.decode()
    assert status == 200 and kind.startswith("text/html")
    # Every script, style, image and font is inline or served by tljax itself.
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text), "external resource"
    assert "@import" not in text and "url(" not in text


def test_two_tabs_answering_one_episode_record_one_answer(page):
    oracle, client, path, _ = page
    client.wait_pending(0)
    replies: list[tuple[int, dict]] = []
    tabs = [threading.Thread(target=lambda label=label: replies.append(client.answer(0, label)))
            for label in ("safe", "unsafe", "skip", "safe")]  # fmt: skip
    for tab in tabs:
        tab.start()
    for tab in tabs:
        tab.join(timeout=30)
    assert sorted(status for status, _ in replies) == [200, 409, 409, 409]
    records = read_labels(path)
    assert len(records) == 1 and records[0].episode == 0
    winner = next(body for status, body in replies if status == 200)
    assert winner["recorded"]["label"] == {True: "safe", False: "unsafe", None: "skip"}[
        records[0].label
    ]


def test_the_page_serves_the_frames_and_the_learned_dfa(page):
    oracle, client, _, _ = page
    client.wait_pending(0)
    status, gif, kind = client.get("/api/episode/0.gif")
    assert status == 200 and kind == "image/gif" and gif.startswith(b"GIF8")
    assert client.get("/api/episode/3.gif")[0] == 404  # not waiting
    assert client.get("/nowhere")[0] == 404
    assert client.get("/api/dfa.svg")[0] == 404  # no phi_hat yet
    oracle.observe({"learned": "ab | cd", "alphabet": LETTERS, "depth": 5, "answers": 3})
    current = client.state()
    assert current["progress"]["learned"] == "ab | cd"
    assert current["dot"].startswith("digraph") and "doublecircle" in current["dot"]
    status, svg, kind = client.get("/api/dfa.svg")
    if shutil.which("dot") is None:
        assert status == 404 and not current["has_svg"]
    else:
        assert status == 200 and kind == "image/svg+xml" and b"<svg" in svg


def test_a_taken_port_is_a_value_error():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(ValueError, match=f"--port {taken.getsockname()[1]} is in use"):
            WebOracle(port=taken.getsockname()[1], announce=False)


def test_the_server_listens_on_the_loopback_only(page):
    oracle, client, _, _ = page
    assert oracle._server.server_address[0] == "127.0.0.1"


@pytest.mark.slow
def test_a_run_resumed_on_the_page_asks_only_about_episodes_not_answered(tmp_path):
    """A person answers 19 episodes at the terminal and stops (Ctrl-D) before the checkpoint
    after episode 31; the run resumed with --oracle web shows episodes 19..31 only: 16..18,
    answered after the last checkpoint, are reused from the labels file."""
    config = LETTER.replace(episodes=32, refit_every=5, checkpoint_every=4)
    out, prompts = tmp_path / "run", []

    def person(prompt: str) -> str:
        prompts.append(prompt)
        if len(prompts) > 19:
            raise EOFError
        return "su"[len(prompts) % 2]

    with pytest.raises(EOFError):
        run_online(config, LETTER_SHIELD, "ab | cd", str(out), oracle="terminal",
                   input_fn=person, progress=False)  # fmt: skip
    before = read_labels(out / "labels.jsonl", LETTERS)
    assert [r.episode for r in before] == list(range(19))
    port, results = free_port(), {}
    runner = threading.Thread(target=lambda: results.update(run_online(
        config, LETTER_SHIELD, "ab | cd", str(out), oracle="web", port=port, resume=True,
        progress=False)), daemon=True)  # fmt: skip
    runner.start()
    wait_listening(port, runner)
    client = Client(port)
    for e in range(19, 32):
        shown = client.wait_pending(e)["pending"]
        status, body = client.answer(e, "unsafe")
        assert status == 200 and body["recorded"]["trace"] == shown["trace"]
    runner.join(timeout=120)
    assert not runner.is_alive()
    after = read_labels(out / "labels.jsonl", LETTERS)
    assert [r.episode for r in after] == list(range(32))
    assert after[:19] == before
    assert [(r.label, r.source) for r in after[19:]] == [(False, "person")] * 13
    assert results["labels"] == 32 and results["episodes"] == 32


# --- The real browser ---------------------------------------------------------------------

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


def _browser_missing() -> str | None:
    if CHROMIUM is None or CHROMEDRIVER is None:
        return "Chromium or chromedriver is not installed (make browser-deps)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (make browser-deps)"
    return None




@pytest.mark.skipif(_browser_missing() is not None, reason=str(_browser_missing()))
def test_a_person_labels_three_episodes_by_key_presses_in_a_real_browser(tmp_path):
    from PIL import Image
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    config = LETTER.replace(label_budget=2)
    out, port = tmp_path / "web", free_port()
    results: dict = {}

    def run() -> None:
        results.update(run_online(config, LETTER_SHIELD, "ab | cd", str(out), oracle="web",
                                  port=port, progress=False))  # fmt: skip

    runner = threading.Thread(target=run, daemon=True)
    runner.start()
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                 "--window-size=1200,900"):  # fmt: skip
        options.add_argument(flag)
    wait_listening(port, runner)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    keys = {"s": True, " ": None, "u": False}  # the budget of 2 answers ends the asking
    try:
        driver.get(f"http://127.0.0.1:{port}/")
        wait = WebDriverWait(driver, 240)  # the first episodes come after the chunk compiles
        for e, key in enumerate(keys):
            wait.until(lambda d, e=e: d.find_element(By.ID, "episode-id").text == str(e)
                       and d.find_element(By.ID, "safe").is_enabled())  # fmt: skip
            trace = driver.find_element(By.ID, "trace").text
            if e == 2:
                shot = tmp_path / "page.png"
                driver.save_screenshot(str(shot))
            driver.find_element(By.TAG_NAME, "body").send_keys(key)
            wait.until(lambda d, e=e: f"episode {e} saved" in d.find_element(By.ID, "message").text)
            record = read_labels(out / "labels.jsonl", LETTERS)[-1]
            assert (record.episode, record.label, record.source) == (e, keys[key], "person")
            assert " ".join(record.trace) == trace or (record.trace == "" and "no letter" in trace)
    finally:
        driver.quit()
    runner.join(timeout=240)
    assert not runner.is_alive()
    assert results["labels"] == 2 and results["asked"] == 3  # a skip is asked, not an answer
    assert [r.label for r in read_labels(out / "labels.jsonl")] == [True, None, False]
    assert shot.stat().st_size > 20_000
    pixels = np.asarray(Image.open(shot).convert("L"), np.float64)
    assert pixels.shape == (900, 1200) or pixels.shape[1] == 1200
    assert pixels.std() > 20  # not blank: text, buttons, the episode's frames
