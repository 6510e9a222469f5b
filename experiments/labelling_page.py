"""A screenshot of the labelling page (``--oracle web``) in the middle of a run, for the README.

    python experiments/labelling_page.py --out experiments/results/online/labelling-page.png

Runs the online loop on Letter-7x7 with the committed shield and ``--oracle web``. A simulated
person answers the first ``--answers`` episodes through the page's own HTTP API (the request its
buttons send), labelling each trace against the constraint; then headless Chromium opens the page
while the next episode waits, and saves a screenshot. That episode is answered too and the run
goes on to its end without asking more (``label_budget``). Needs ``make browser-deps``.
"""

from __future__ import annotations

import argparse
import http.client
import json
import re
import shutil
import socket
import tempfile
import threading
import time

from tljax.agents.online_config import OnlineConfig
from tljax.agents.online_loop import run_online
from tljax.feedback.web import TOKEN_HEADER
from tljax.logic import MTA


def _get(port: int, path: str) -> bytes:
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    connection.request("GET", path)
    return connection.getresponse().read()


def _pending(port: int, timeout_s: float = 300.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            state = json.loads(_get(port, "/api/state"))
        except OSError:  # the page is not served yet: the run is loading the shield
            state = {"pending": None}
        if state["pending"] is not None:
            return state["pending"]
        time.sleep(0.05)
    raise TimeoutError("no episode waited for a label")


def _answer(port: int, token: str, episode: int, label: str) -> None:
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    body = json.dumps({"episode": episode, "label": label})
    connection.request("POST", "/api/label", body=body,
                       headers={"Content-Type": "application/json", TOKEN_HEADER: token})
    response = connection.getresponse()
    if response.status != 200:
        raise RuntimeError(f"answer refused: {response.status} {response.read()!r}")
    response.read()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="experiments/results/online/labelling-page.png")
    parser.add_argument("--run-dir", default=None, help="the run's out dir (default: a temp dir)")
    parser.add_argument("--answers", type=int, default=60)
    parser.add_argument("--constraint", default="ab | cd")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = OnlineConfig(episodes=400, refit_every=10, label_budget=args.answers + 1,
                          seed=args.seed)  # fmt: skip
    out_dir = args.run_dir or tempfile.mkdtemp(prefix="labelling-page-")
    runner = threading.Thread(target=run_online, daemon=True, kwargs=dict(
        config=config, shield_dir="pretrained/letter-shield", constraint=args.constraint,
        out_dir=out_dir, oracle="web", port=port, progress=False,
    ))  # fmt: skip
    runner.start()
    truth = MTA.parse(args.constraint, "abcdefgh")
    episode = _pending(port)
    token = re.search(r'name="tljax-token" content="([^"]+)"', _get(port, "/").decode()).group(1)
    for _ in range(args.answers):
        _answer(port, token, episode["episode"],
                "safe" if truth.satisfied_by(episode["trace"]) else "unsafe")
        episode = _pending(port)
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or ""
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                 "--window-size=1200,1000", "--hide-scrollbars"):  # fmt: skip
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    try:
        driver.get(f"http://127.0.0.1:{port}/")
        time.sleep(3)  # the page polls its state twice a second; the GIF loads
        driver.save_screenshot(args.out)
    finally:
        driver.quit()
    _answer(port, token, episode["episode"],
            "safe" if truth.satisfied_by(episode["trace"]) else "unsafe")
    runner.join()
    print(json.dumps({"screenshot": args.out, "answers": args.answers + 1}))


if __name__ == "__main__":
    main()
