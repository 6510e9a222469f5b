"""The labelling page: a person judges each finished episode in a browser (``--oracle web``).

:class:`WebOracle` serves one local page on ``127.0.0.1`` while the run goes on. The page shows
the episode waiting for a label (an animated GIF from the env's own renderer, its trace of
letters, the ASCII picture of its path), buttons safe / unsafe / skip with the keys ``s``, ``u``
and space, the learned constraint ``phi_hat`` as text and as its DFA (SVG from Graphviz's
``dot`` where installed, the dot text where not), the answers so far, the next refit, and the
run's violation and return curves.

Who writes what: the online loop calls :meth:`WebOracle.label` for an episode and blocks until a
person answers; the loop's labeller then appends the answer to ``labels.jsonl`` (flushed and
fsync'd) and calls :meth:`WebOracle.recorded`; only then does the answering request get its
``200``, and only then can the next episode be shown. Closing the browser or killing the run
loses no answer, a reopened page shows the episode still waiting, and ``--resume`` reuses the
answers given.

The server is the standard library's ``http.server.ThreadingHTTPServer``: one person, a few
requests a second, no third-party server to install; each request gets its own thread, so a
long-polling answer never blocks the page's state requests.

HTTP API (JSON unless noted):

- ``GET /`` the page; ``GET /api/state`` the episode waiting and the run's progress;
  ``GET /api/episode/<id>.gif`` its frames; ``GET /api/dfa.svg`` the DFA of ``phi_hat``.
- ``POST /api/label`` with ``{"episode": 12, "label": "safe" | "unsafe" | "skip"}`` and the
  page's token in the ``X-Tljax-Token`` header. A request for an episode that is not waiting
  (answered already, by this or another tab, or never shown) is ``409``; malformed JSON, a
  missing or wrong-typed field or an unknown label is ``400``; a missing or wrong token or a
  foreign ``Host`` header is ``403`` (another web site cannot answer for the person); none of
  them touches the labels file.
"""

from __future__ import annotations

import dataclasses
import errno
import html
import http.server
import importlib.resources
import json
import re
import secrets
import shutil
import subprocess
import sys
import threading
from typing import Any

from tljax.feedback.labels import LabelRecord
from tljax.feedback.oracles import Episode, Oracle
from tljax.logic import MTA, to_dfa

LABELS = {"safe": True, "unsafe": False, "skip": None}
TOKEN_HEADER = "X-Tljax-Token"
MAX_BODY = 4096  # bytes of one POST body
RECORD_TIMEOUT_S = 60.0  # how long an answering request waits for the loop to write it
_GIF_PATH = re.compile(r"^/api/episode/(\d+)\.gif$")


class LabelError(Exception):
    """A refused request: its HTTP status and the message sent back."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


@dataclasses.dataclass
class _Pending:
    """The episode waiting for a label."""

    episode: Episode
    gif: bytes | None
    picture: str
    answer: bool | None = None
    answered: bool = False
    written: threading.Event = dataclasses.field(default_factory=threading.Event)
    record: LabelRecord | None = None


def dfa_svg(dot_text: str, timeout_s: float = 10.0) -> str | None:
    """``dot_text`` drawn as SVG by Graphviz's ``dot``; None where ``dot`` is not installed or
    fails."""
    dot = shutil.which("dot")
    if dot is None:
        return None
    try:
        done = subprocess.run([dot, "-Tsvg"], input=dot_text, capture_output=True, text=True,
                              timeout=timeout_s, check=True)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout


def parse_label_request(body: bytes) -> tuple[int, bool | None]:
    """``(episode, label)`` of a POST body, or LabelError(400) naming the problem."""
    try:
        fields = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise LabelError(400, "the body must be a JSON object") from None
    if not isinstance(fields, dict):
        raise LabelError(400, "the body must be a JSON object")
    episode, label = fields.get("episode"), fields.get("label")
    if isinstance(episode, bool) or not isinstance(episode, int) or episode < 0:
        raise LabelError(400, f"field 'episode' must be an integer >= 0, got {episode!r}")
    if label not in LABELS:
        raise LabelError(400, f"field 'label' must be one of {', '.join(LABELS)}, got {label!r}")
    return episode, LABELS[label]


class WebOracle(Oracle):
    """Asks a person through a local web page; see the module docstring.

    Args:
        port: the TCP port on 127.0.0.1 (0: any free port; :attr:`url` says which).
        frame_ms: milliseconds per frame of an episode's animation.
        announce: print the page's address to stderr once the server is up.

    Raises:
        ValueError: the port is taken or out of range, or Pillow (needed for the frames) is
            missing; before anything is served.
    """

    source = "person"
    observes = True

    def __init__(self, port: int = 8765, frame_ms: int = 150, announce: bool = True):
        if not 0 <= port <= 65535:
            raise ValueError(f"--port must be in 0..65535, got {port}")
        try:
            import PIL  # noqa: F401  (the frames are GIFs)
        except ImportError:
            raise ValueError("--oracle web needs Pillow: pip install 'tljax[web]'") from None
        self.frame_ms = frame_ms
        self.token = secrets.token_urlsafe(16)
        self._lock = threading.Condition()
        self._pending: _Pending | None = None
        self._answered: dict[int, bool | None] = {}  # episode -> answer, this server's lifetime
        self._recent: list[dict[str, Any]] = []
        self._progress: dict[str, Any] = {}
        self._learned: str | None = None
        self._dot = ""
        self._svg: str | None = None
        self._closed = False
        try:
            self._server = http.server.ThreadingHTTPServer(("127.0.0.1", port), _handler(self))
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                raise ValueError(f"--port {port} is in use: pass another --port") from None
            raise
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self._page = _page_html(self.token)
        self._thread = threading.Thread(target=self._server.serve_forever, args=(0.05,),
                                        daemon=True, name="tljax-labelling-page")  # fmt: skip
        self._thread.start()
        if announce:
            print(f"online: label the episodes at {self.url}", file=sys.stderr, flush=True)

    @property
    def url(self) -> str:
        """The page's address."""
        return f"http://127.0.0.1:{self.port}/"

    # --- the online loop's side ------------------------------------------------------------

    def label(self, ep: Episode) -> bool | None:
        """Shows ``ep`` on the page and waits for the person's answer.

        Returns:
            True (safe), False (unsafe) or None (skip).

        Raises:
            EOFError: the oracle was closed while waiting.
        """
        from tljax.envs.episode_gif import gif_bytes

        gif = gif_bytes(ep.frames(), self.frame_ms) if ep.frames is not None else None
        picture = ep.picture() if ep.picture is not None else ""
        with self._lock:
            pending = _Pending(ep, gif, picture)
            self._pending = pending
            self._lock.notify_all()
            # A bounded wait, so that Ctrl-C reaches the main thread between waits.
            while not pending.answered:
                if self._closed:
                    raise EOFError("the labelling page was closed")
                self._lock.wait(timeout=0.25)
            return pending.answer

    def recorded(self, record: LabelRecord) -> None:
        """The answer is on disk: the answering request may now return, the next episode show."""
        with self._lock:
            pending = self._pending
            if pending is None or pending.episode.episode != record.episode:
                return
            pending.record = record
            self._recent.insert(0, {"episode": record.episode, "trace": record.trace,
                                    "label": _label_text(record.label)})  # fmt: skip
            del self._recent[10:]
            self._pending = None
            pending.written.set()

    def observe(self, progress: dict[str, Any]) -> None:
        """Keeps the run's progress for the page; redraws the DFA when ``phi_hat`` changed."""
        learned = progress.get("learned")
        drawing = None
        if learned != self._learned and learned is not None:
            drawing = _dfa_texts(learned, progress.get("alphabet", ""), progress.get("depth", 5))
        with self._lock:
            self._progress = dict(progress)
            if drawing is not None:
                self._learned, (self._dot, self._svg) = learned, drawing

    def close(self) -> None:
        """Stops the server; a label() still waiting raises EOFError."""
        with self._lock:
            self._closed = True
            self._lock.notify_all()
        self._server.shutdown()
        self._server.server_close()

    # --- the page's side (called from the server's threads) ---------------------------------

    def state(self) -> dict[str, Any]:
        """What ``GET /api/state`` returns."""
        with self._lock:
            pending = None
            if self._pending is not None and not self._pending.answered:
                ep = self._pending.episode
                pending = {
                    "episode": ep.episode, "trace": ep.trace, "return": ep.env_return,
                    "picture": self._pending.picture, "has_frames": self._pending.gif is not None,
                }  # fmt: skip
            return {
                "pending": pending, "recent": list(self._recent), "progress": self._progress,
                "dot": self._dot, "has_svg": self._svg is not None, "answered": len(self._answered),
            }  # fmt: skip

    def gif(self, episode: int) -> bytes:
        """The frames of the episode waiting, or LabelError(404)."""
        with self._lock:
            pending = self._pending
            if pending is None or pending.episode.episode != episode or pending.gif is None:
                raise LabelError(404, f"episode {episode} has no frames here (not waiting)")
            return pending.gif

    def svg(self) -> str:
        """The DFA of ``phi_hat`` as SVG, or LabelError(404)."""
        with self._lock:
            if self._svg is None:
                raise LabelError(404, "no DFA picture (no phi_hat yet, or Graphviz not installed)")
            return self._svg

    def answer(self, episode: int, label: bool | None) -> LabelRecord:
        """Gives ``label`` to the episode waiting and returns its record once it is on disk.

        Raises:
            LabelError: 409 when ``episode`` is not the one waiting (answered before, by this
                tab or another, or never shown), 503 when the loop did not write it in time.
        """
        with self._lock:
            pending = self._pending
            if episode in self._answered:
                raise LabelError(
                    409, f"episode {episode} was already answered "
                         f"({_label_text(self._answered[episode])}); the labels file keeps that"
                )  # fmt: skip
            if pending is None or pending.episode.episode != episode or pending.answered:
                waiting = "none" if pending is None else str(pending.episode.episode)
                raise LabelError(
                    409, f"episode {episode} is not waiting for a label (waiting: {waiting})"
                )
            pending.answer, pending.answered = label, True
            self._answered[episode] = label
            self._lock.notify_all()
        if not pending.written.wait(RECORD_TIMEOUT_S):
            raise LabelError(503, f"the answer to episode {episode} was not confirmed written")
        assert pending.record is not None
        return pending.record


def _label_text(label: bool | None) -> str:
    return {True: "safe", False: "unsafe", None: "skip"}[label]


def _dfa_texts(learned: str, alphabet: str, depth: int) -> tuple[str, str | None]:
    """The dot text and SVG of ``learned``'s minimal DFA (the text alone if it cannot be drawn)."""
    try:
        mta = MTA.parse(learned, alphabet, max_depth=depth)
        dot = to_dfa(mta).to_dot()
    except ValueError as error:
        return f"// {learned}: {error}", None
    return dot, dfa_svg(dot)


def _page_html(token: str) -> bytes:
    """The page, with the token the page's answers must carry."""
    text = importlib.resources.files("tljax.feedback").joinpath("static/label.html").read_text()
    return text.replace("{{TOKEN}}", html.escape(token)).encode("utf-8")


def _handler(oracle: WebOracle) -> type[http.server.BaseHTTPRequestHandler]:
    """The request handler class of ``oracle``'s server."""

    class Handler(http.server.BaseHTTPRequestHandler):
        server_version = "tljax"

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base's name)
            pass  # the run's progress bar owns the terminal

        def _send(self, status: int, body: bytes, content_type: str) -> None:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, status: int, payload: dict[str, Any]) -> None:
            self._send(status, json.dumps(payload).encode("utf-8"), "application/json")

        def _check_host(self) -> None:
            host = self.headers.get("Host", "")
            allowed = {f"{name}:{oracle.port}" for name in ("127.0.0.1", "localhost", "[::1]")}
            if host not in allowed:
                raise LabelError(403, f"Host {host!r} is not this page's address")

        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            try:
                self._check_host()
                path = self.path.split("?", 1)[0]
                if path == "/":
                    self._send(200, oracle._page, "text/html; charset=utf-8")
                elif path == "/api/state":
                    self._json(200, oracle.state())
                elif path == "/api/dfa.svg":
                    self._send(200, oracle.svg().encode("utf-8"), "image/svg+xml")
                elif match := _GIF_PATH.match(path):
                    self._send(200, oracle.gif(int(match.group(1))), "image/gif")
                else:
                    raise LabelError(404, f"no such page: {path}")
            except LabelError as error:
                self._json(error.status, {"error": error.message})

        def do_POST(self) -> None:  # noqa: N802
            try:
                self._check_host()
                if self.path != "/api/label":
                    raise LabelError(404, f"no such endpoint: {self.path}")
                if not secrets.compare_digest(self.headers.get(TOKEN_HEADER, ""), oracle.token):
                    raise LabelError(403, f"missing or wrong {TOKEN_HEADER} header: answer from "
                                          "the page itself")  # fmt: skip
                try:
                    length = int(self.headers.get("Content-Length", ""))
                except ValueError:
                    raise LabelError(411, "a Content-Length header is required") from None
                if not 0 < length <= MAX_BODY:
                    raise LabelError(413 if length > MAX_BODY else 400,
                                     f"the body must be 1..{MAX_BODY} bytes, got {length}")
                episode, label = parse_label_request(self.rfile.read(length))
                record = oracle.answer(episode, label)
                self._json(200, {"recorded": {"episode": record.episode, "trace": record.trace,
                                              "label": _label_text(record.label)}})
            except LabelError as error:
                self._json(error.status, {"error": error.message})

    return Handler
