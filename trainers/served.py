"""Evaluate any served VLM: the ``openai:MODEL`` policy and its concurrent episode runner.

``python -m trainers.evaluate --policy openai:MODEL --base-url URL [--api-key KEY] [--concurrency K]`` sends
every turn to an OpenAI-compatible chat-completions endpoint (``transformers serve``, vLLM, the OpenAI API)
through the official ``openai`` client (imported only here, only when such a policy runs). The conversation is
the env's own (``env.unwrapped.conversation``): :func:`openai_messages` turns its content parts into OpenAI's
(text parts, each ``{"type": "image"}`` part filled in order with the next image as a base64 PNG data URL;
system and assistant turns as plain text). The reply text goes to ``env.step`` verbatim: a malformed or empty
reply is the env's invalid action, scored like any other.

Transport: each request has its own timeout (``request_timeout``); a connection error, a timeout, 408, 409,
429 or 5xx is retried up to ``max_retries`` times after ``min(backoff_max_s, backoff_s * 2**i) * U[0.5, 1]``
seconds (a 429's ``Retry-After`` is honoured up to ``backoff_max_s``). 401, 403 and 404 (wrong key, model or
URL) stop the run (:class:`ServedError`). Any other failure, or a retryable one after the last retry, ends
that episode as a *transport failure* (:class:`TransportError`): its record holds ``"transport_error"`` and the
turns done so far, and the evaluation leaves it out of the scored metrics and counts it separately.

Concurrency (:func:`run_served`): ``concurrency`` slots, each with its own env and policy, run episodes from a
shared queue; each episode's turns stay in order. The requests are coroutines of one ``AsyncOpenAI`` client
on this thread's asyncio loop. Each slot runs :func:`trainers.episodes.run_episode` unchanged in a thread of
its own; that thread's env calls (rendering: OpenGL, bound to one thread) and task loads come back to the
loop's thread (:class:`_LoopEnv`), so all GL work stays on one thread while other slots wait on the server.

Per turn, the record's ``turn_log`` holds the raw reply text, ``prompt_tokens`` / ``completion_tokens`` (the
server's ``usage``; None where it sends none), ``latency_s`` (of the request that answered), ``attempts``,
``finish_reason`` and ``malformed`` (the reply had no text).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hashlib
import os
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from gizmo_gym.config import check_int, check_real
from gizmo_gym.conversation import image_data_url
from gizmo_gym.conversation import openai_messages as _openai_messages
from gizmo_gym.errors import ConfigError
from trainers.policies import Policy, PolicyError, PolicyInput

__all__ = ["PREFIX", "ServedConfig", "ServedError", "TransportError", "ServedPolicy", "openai_messages",
           "png_data_url", "backoff_delay", "error_kind", "request_turn", "run_served", "served_summary",
           "is_served", "DEFAULT_API_KEY"]

PREFIX = "openai:"
"""Policy names ``openai:MODEL`` are served models (``MODEL``: the id the server expects)."""
DEFAULT_API_KEY = "EMPTY"
"""The key sent when neither ``--api-key`` nor ``OPENAI_API_KEY`` gives one (local servers ignore it)."""
_RETRY_STATUS = (408, 409, 429)
_FATAL_STATUS = (401, 403, 404)


def is_served(name: str) -> bool:
    """Whether policy name ``name`` is ``openai:MODEL``."""
    return name.startswith(PREFIX) and len(name) > len(PREFIX)


@dataclass
class ServedConfig:
    """How an ``openai:MODEL`` policy talks to its server (YAML ``served:`` of an eval config; CLI flags
    override it). None of these fields change what an episode is, except ``max_tokens`` and ``temperature``.

    Attributes:
        base_url: the API root (e.g. ``http://localhost:8000/v1``); None: ``OPENAI_BASE_URL``, else OpenAI's.
        concurrency: episodes in flight at once (one env per slot).
        max_retries: retries of a request after a transient failure.
        request_timeout: seconds one request may take.
        backoff_s: delay before the first retry; doubled per retry, capped at ``backoff_max_s``, jittered.
        backoff_max_s: the longest delay between two attempts.
        max_tokens: per-turn completion cap (``max_completion_tokens``).
        temperature: sampling temperature (0: greedy, on the servers that map it so).
    """

    base_url: str | None = None
    concurrency: int = 1
    max_retries: int = 5
    request_timeout: float = 120.0
    backoff_s: float = 1.0
    backoff_max_s: float = 30.0
    max_tokens: int = 256
    temperature: float = 0.0

    def validate(self) -> "ServedConfig":
        """Check every field; return ``self``. Raises ``ConfigError`` naming the field."""
        check_int("served.concurrency", self.concurrency, 1, 1024)
        check_int("served.max_retries", self.max_retries, 0, 100)
        check_real("served.request_timeout", self.request_timeout, 0.0, lo_open=True)
        check_real("served.backoff_s", self.backoff_s, 0.0)
        check_real("served.backoff_max_s", self.backoff_max_s, 0.0)
        check_int("served.max_tokens", self.max_tokens, 1)
        check_real("served.temperature", self.temperature, 0.0, 2.0)
        if self.base_url is not None and not str(self.base_url).startswith(("http://", "https://")):
            raise ConfigError(f"served.base_url: expected an http:// or https:// URL, got {self.base_url!r}")
        return self


class ServedError(PolicyError):
    """The server refused the run itself (401, 403, 404: wrong key, model id or URL): every episode would fail."""


class TransportError(PolicyError):
    """A request that got no usable answer: a non-retryable error, or a retryable one after the last retry."""


# --------------------------------------------------------------------------------------------------
# messages


png_data_url = image_data_url
"""A PIL image as a ``data:image/png;base64,...`` URL (``gizmo_gym.conversation.image_data_url``)."""


def openai_messages(messages: Sequence[dict], images: Sequence, encode: Callable = png_data_url) -> list[dict]:
    """The env's chat messages as OpenAI chat-completions messages (``gizmo_gym.conversation.openai_messages``).

    Raises:
        PolicyError: the image parts and ``images`` differ in number, or a part type is unknown.
    """
    try:
        return _openai_messages(messages, images, encode=encode)
    except ValueError as e:
        raise PolicyError(str(e)) from None


# --------------------------------------------------------------------------------------------------
# one request, with retries


def error_kind(exc: BaseException) -> str:
    """``"retry"`` (connection error, timeout, 408, 409, 429, 5xx), ``"fatal"`` (401, 403, 404) or
    ``"reject"`` (any other status: the request itself was refused, e.g. 400 for a too-long conversation). A body
    that is not JSON (the client raises ``ValueError``) is retried: the model's text never got here."""
    import openai

    if isinstance(exc, (openai.APIConnectionError, ValueError)):  # APIConnectionError includes APITimeoutError
        return "retry"
    if isinstance(exc, openai.APIStatusError):
        s = exc.status_code
        return "retry" if s in _RETRY_STATUS or s >= 500 else "fatal" if s in _FATAL_STATUS else "reject"
    return "reject"


def _retry_after(exc) -> float | None:
    headers = getattr(getattr(exc, "response", None), "headers", None) or {}
    try:
        return float(headers.get("retry-after"))
    except (TypeError, ValueError):
        return None


def backoff_delay(retry: int, cfg: ServedConfig, rng: random.Random, retry_after: float | None = None) -> float:
    """Seconds to wait before retry ``retry`` (1, 2, ...): ``min(backoff_max_s, backoff_s * 2**(retry-1))``
    times a uniform jitter in [0.5, 1]; at least ``retry_after`` (capped at ``backoff_max_s``) when given."""
    d = min(cfg.backoff_max_s, cfg.backoff_s * 2.0 ** (retry - 1)) * rng.uniform(0.5, 1.0)
    if retry_after is not None:
        d = max(d, min(retry_after, cfg.backoff_max_s))
    return d


def _describe(exc: BaseException) -> str:
    status = getattr(exc, "status_code", None)
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}" + (f" (HTTP {status})" if status else "") + (f": {msg[:300]}" if msg else "")


def _turn_record(resp, latency: float, attempts: int) -> dict:
    choices = getattr(resp, "choices", None)
    choice = choices[0] if isinstance(choices, list) and choices else None
    text = getattr(getattr(choice, "message", None), "content", None)
    usage = getattr(resp, "usage", None)

    def tokens(name):
        v = getattr(usage, name, None)
        return int(v) if isinstance(v, int) else None

    return {"reply": text if isinstance(text, str) else "", "prompt_tokens": tokens("prompt_tokens"),
            "completion_tokens": tokens("completion_tokens"), "latency_s": float(latency), "attempts": attempts,
            "finish_reason": getattr(choice, "finish_reason", None), "malformed": not isinstance(text, str)}


class _Stopped(Exception):
    """The run is stopping (another slot failed): abandon this episode unrecorded."""


async def request_turn(client, model: str, messages: list[dict], cfg: ServedConfig, rng: random.Random,
                       stop: threading.Event | None = None) -> dict:
    """One chat completion with retries; returns the turn's ``turn_log`` entry (see the module docstring).

    Raises:
        ServedError: 401 / 403 / 404.
        TransportError: a refused request, or a transient failure after ``cfg.max_retries`` retries.
    """
    import openai

    attempts = 0
    while True:
        if stop is not None and stop.is_set():
            raise _Stopped()
        attempts += 1
        t0 = time.perf_counter()
        try:
            resp = await client.chat.completions.create(
                model=model, messages=messages, max_completion_tokens=cfg.max_tokens, temperature=cfg.temperature,
                timeout=cfg.request_timeout)
        except (openai.APIError, ValueError) as e:  # the client's errors; ValueError: a body that is not JSON
            kind = error_kind(e)
            if kind == "fatal":
                raise ServedError(f"the server refused the run: {_describe(e)}") from e
            if kind == "retry" and attempts <= cfg.max_retries:
                await asyncio.sleep(backoff_delay(attempts, cfg, rng, _retry_after(e)))
                continue
            raise TransportError(f"{_describe(e)} (after {attempts} attempt(s))") from e
        return _turn_record(resp, time.perf_counter() - t0, attempts)


# --------------------------------------------------------------------------------------------------
# the policy


class _Runtime:
    """An asyncio loop (on some thread) and the ``AsyncOpenAI`` client that lives on it."""

    def __init__(self, loop, client, cfg: ServedConfig, stop: threading.Event):
        self.loop, self.client, self.cfg, self.stop = loop, client, cfg, stop
        self.thread_id: int | None = None

    def run(self, coro):
        """Run ``coro`` on the loop from another thread and return its result (or raise its error)."""
        if threading.get_ident() == self.thread_id:
            coro.close()
            raise PolicyError("a served policy blocks on its event loop: call act() from another thread")
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result()

    def call(self, fn, *args, **kwargs):
        """Run the plain function ``fn`` on the loop's thread and return its result (or raise its error)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()

        def run():
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(fn(*args, **kwargs))
                except BaseException as e:  # handed to the caller's thread
                    fut.set_exception(e)

        self.loop.call_soon_threadsafe(run)
        return fut.result()


def _make_client(cfg: ServedConfig, api_key: str | None):
    try:
        from openai import AsyncOpenAI
    except ImportError as e:  # pragma: no cover - depends on the install
        raise PolicyError("openai: policies need the 'openai' package: pip install -e '.[serve]'") from e
    key = api_key or os.environ.get("OPENAI_API_KEY") or DEFAULT_API_KEY
    # retries are ours (counted, jittered, per request); the client's own are off
    return AsyncOpenAI(base_url=cfg.base_url, api_key=key, max_retries=0, timeout=cfg.request_timeout)


def _standalone_runtime(cfg: ServedConfig, api_key: str | None) -> _Runtime:
    """A loop on a daemon thread of its own, for a policy used outside :func:`run_served`."""
    loop = asyncio.new_event_loop()
    started = threading.Event()
    rt = _Runtime(loop, None, cfg, threading.Event())

    def serve():
        asyncio.set_event_loop(loop)
        rt.thread_id = threading.get_ident()
        started.set()
        loop.run_forever()

    threading.Thread(target=serve, name="served-policy-loop", daemon=True).start()
    started.wait()

    async def make():
        return _make_client(cfg, api_key)

    rt.client = asyncio.run_coroutine_threadsafe(make(), loop).result()
    return rt


class ServedPolicy(Policy):
    """``openai:MODEL``: one chat-completions request per turn to an OpenAI-compatible server.

    ``act`` blocks until the reply (after retries) and returns its text; :attr:`turns` holds the episode's
    ``turn_log`` entries so far. Built alone (``make_policy("openai:MODEL")``) it runs its own loop thread;
    :func:`run_served` gives its slots one shared loop and client.

    Args:
        model: the model id the server expects.
        config: the transport settings (default: :class:`ServedConfig`).
        api_key: the key (None: ``OPENAI_API_KEY``, else :data:`DEFAULT_API_KEY`).
        seed: seeds the retry jitter per episode.
    """

    needs_images = True

    def __init__(self, model: str, config: ServedConfig | None = None, api_key: str | None = None, seed: int = 0,
                 *, runtime: _Runtime | None = None):
        if not model:
            raise PolicyError("openai: policies need a model id: openai:MODEL")
        self.model = model
        self.name = PREFIX + model
        self.config = (config or ServedConfig()).validate()
        self.seed = seed
        self.runtime = runtime if runtime is not None else _standalone_runtime(self.config, api_key)
        self.turns: list[dict] = []
        self._rng = random.Random(seed)
        self._urls: dict = {}

    def reset(self, seed: int | None = None) -> None:
        self.turns = []
        self._urls = {}
        self._rng = random.Random(self.seed if seed is None else seed)

    def _encode(self, image) -> str:
        # the conversation re-sends earlier images every turn: encode each distinct image once per episode
        key = (image.mode, image.size, hashlib.blake2b(image.tobytes(), digest_size=16).digest())
        if key not in self._urls:
            self._urls[key] = png_data_url(image)
        return self._urls[key]

    def act(self, obs: PolicyInput) -> str:
        messages = openai_messages(obs.messages, list(obs.images), self._encode)
        rt = self.runtime
        turn = rt.run(request_turn(rt.client, self.model, messages, self.config, self._rng, rt.stop))
        self.turns.append(turn)
        return turn["reply"]


# --------------------------------------------------------------------------------------------------
# the concurrent runner


class _LoopEnv:
    """A slot's env as seen from the slot's thread: ``reset`` and ``step`` (they render: OpenGL) run on the
    loop's thread; ``unwrapped.conversation`` (numpy and PIL only) runs here. Nothing else is exposed."""

    def __init__(self, env, rt: _Runtime):
        self._env, self._rt = env, rt
        self.unwrapped = _LoopUnwrapped(env.unwrapped)

    def reset(self, **kwargs):
        return self._rt.call(self._env.reset, **kwargs)

    def step(self, action):
        return self._rt.call(self._env.step, action)


class _LoopUnwrapped:
    def __init__(self, env):
        self._env = env

    def conversation(self, observations, actions, **kwargs):
        return self._env.conversation(observations, actions, **kwargs)


def _failure_record(task, x0, initializer: str, seed: int, turns: list[dict], err: Exception) -> dict:
    return {"task_id": task.task_id, "dataset": task.dataset, "category": task.category, "mismatch": task.mismatch,
            "symmetric": task.symmetry is not None, "initializer": initializer, "seed": int(seed),
            "initial_pose": x0.to_dict(), "actions": [t["reply"] for t in turns], "turns": len(turns),
            "turn_log": list(turns), "transport_error": str(err)}


def run_served(cfg, units: Sequence[tuple[int, int]], prepare: Callable, on_episode: Callable, *,
               api_key: str | None = None) -> None:
    """Run the episodes ``units`` of an ``openai:MODEL`` evaluation, ``cfg.served.concurrency`` at a time.

    Args:
        cfg: the run's ``trainers.evaluate.EvalConfig`` (``policy``, ``env``, ``served``, ``blank_images``).
        units: ``(task index, initializer position)`` pairs, handed out in this order.
        prepare: ``prepare(k, j) -> (task, x0, initializer, seed, keep)``; runs on this thread (it may render).
        on_episode: ``on_episode(k, j, record or None)`` once per finished episode (None: ``keep`` skipped
            it), on this thread; a transport failure's record holds ``transport_error``.
        api_key: the key (None: ``OPENAI_API_KEY``, else :data:`DEFAULT_API_KEY`).

    Raises:
        ServedError: the server refused the run (the episodes finished before stay reported).
    """
    if not units:
        return
    asyncio.run(_run_all(cfg, list(units), prepare, on_episode, api_key))


async def _run_all(cfg, units, prepare, on_episode, api_key) -> None:
    from gizmo_gym.env_config import make_env
    from trainers.episodes import run_episode

    loop = asyncio.get_running_loop()
    scfg = cfg.served.validate()
    stop = threading.Event()
    rt = _Runtime(loop, _make_client(scfg, api_key), scfg, stop)
    rt.thread_id = threading.get_ident()
    model = cfg.policy[len(PREFIX):]
    n = min(scfg.concurrency, len(units))
    envs = []
    lock = threading.Lock()
    queue = iter(units)

    def next_unit():
        with lock:
            return next(queue, None)

    def slot(i: int) -> None:
        env = _LoopEnv(envs[i], rt)
        policy = ServedPolicy(model, scfg, seed=cfg.seed, runtime=rt)
        while not stop.is_set():
            unit = next_unit()
            if unit is None:
                return
            k, j = unit
            task, x0, init_name, seed, keep = rt.call(prepare, k, j)
            try:
                rec = run_episode(env, policy, task, x0, init_name, seed, keep=keep, blank_images=cfg.blank_images)
                if rec is not None:
                    rec["turn_log"] = list(policy.turns)
            except _Stopped:
                return
            except TransportError as e:
                rec = _failure_record(task, x0, init_name, seed, policy.turns, e)
            rt.call(on_episode, k, j, rec)

    def start(i: int) -> asyncio.Future:
        fut = loop.create_future()

        def body():
            try:
                slot(i)
            except BaseException as e:  # handed to the loop (bound now: the name is gone after this block)
                loop.call_soon_threadsafe(lambda err=e: fut.done() or fut.set_exception(err))
            else:
                loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(None))

        # daemon threads: an interrupted run must not wait for a slot blocked on a stopped loop
        threading.Thread(target=body, name=f"served-slot-{i}", daemon=True).start()
        return fut

    try:
        envs.extend(make_env(cfg.env) for _ in range(n))
        futs = [start(i) for i in range(n)]
        done, pending = await asyncio.wait(futs, return_when=asyncio.FIRST_EXCEPTION)
        if pending:  # a slot failed: the others stop at their next request
            stop.set()
            await asyncio.wait(pending)
        for f in futs:
            if f.exception() is not None:
                raise f.exception()
    finally:
        stop.set()
        for env in envs:
            env.close()
        await rt.client.close()


def served_summary(episodes: list[dict]) -> dict | None:
    """Requests, retries, token totals, mean latency and transport failures over the records' ``turn_log``
    (None when no record has one: not a served policy)."""
    logs = [e for e in episodes if "turn_log" in e]
    if not logs:
        return None
    turns = [t for e in logs for t in e["turn_log"]]

    def total(key):
        vals = [t[key] for t in turns if t.get(key) is not None]
        return int(sum(vals)) if vals else None

    lat = [t["latency_s"] for t in turns]
    return {"requests": len(turns), "retries": int(sum(t["attempts"] - 1 for t in turns)),
            "prompt_tokens": total("prompt_tokens"), "completion_tokens": total("completion_tokens"),
            "mean_latency_s": float(sum(lat) / len(lat)) if lat else None,
            "malformed_replies": int(sum(bool(t.get("malformed")) for t in turns)),
            "transport_failures": int(sum("transport_error" in e for e in logs))}
