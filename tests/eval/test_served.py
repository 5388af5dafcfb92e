"""trainers.served: the openai:MODEL policy against real HTTP servers.

- a scripted OpenAI-compatible server (``http.server`` on 127.0.0.1 in a thread): retries with backoff after 503,
  transport failures recorded and left out of the scores, a refused key stopping the run, malformed replies as
  the env's invalid action, and a transport failure run again on resume;
- ``transformers serve`` with the tiny offline VLM (``slow``): records, usage, and rewards replayed exactly.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from gizmo_gym.env_config import EnvConfig, make_env
from gizmo_gym.pose import PoseState
from trainers import served
from trainers.evaluate import EvalConfig, evaluate, main, write_outputs
from trainers.episodes import TaskSource, run_episode
from trainers.policies import PolicyError, ScriptedPolicy
from trainers.served import ServedConfig, ServedError, backoff_delay, openai_messages

REPO = Path(__file__).resolve().parents[2]

# --------------------------------------------------------------------------------------------------
# a scripted OpenAI-compatible server


class ScriptedServer:
    """Answers POST /v1/chat/completions from a script, one item per request, in arrival order (or from
    ``respond(request body)``): an ``int`` is an HTTP error status, ``None`` a reply whose content is null, a
    ``str`` the reply text; past the end of the script every request gets 503. ``usage.prompt_tokens`` is the
    number of image parts in the request (so a test can check the images were sent), ``completion_tokens`` the
    reply's word count."""

    def __init__(self, script=(), respond=None):
        self.script = list(script)
        self.respond = respond
        self.requests: list[dict] = []
        self.statuses: list[int] = []
        self.keys: list[str] = []
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["content-length"])))
                with outer.lock:
                    item = outer.respond(body) if outer.respond else outer.script.pop(0) if outer.script else 503
                    outer.requests.append(body)
                    outer.keys.append(self.headers.get("authorization", ""))
                    outer.statuses.append(item if isinstance(item, int) else 200)
                if isinstance(item, int):
                    data = json.dumps({"error": {"message": f"scripted {item}", "type": "server_error"}}).encode()
                    self.send_response(item)
                else:
                    n_images = sum(p.get("type") == "image_url" for m in body["messages"]
                                   if isinstance(m["content"], list) for p in m["content"])
                    data = json.dumps({
                        "id": "x", "object": "chat.completion", "created": 0, "model": body["model"],
                        "choices": [{"index": 0, "finish_reason": "stop",
                                     "message": {"role": "assistant", "content": item}}],
                        "usage": {"prompt_tokens": n_images, "completion_tokens": len((item or "").split()),
                                  "total_tokens": n_images}}).encode()
                    self.send_response(200)
                self.send_header("content-type", "application/json")
                self.send_header("content-length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def served_cfg(task_dir, url, **served_kw):
    s = dict(base_url=url, backoff_s=0.001, backoff_max_s=0.01, max_retries=3)
    s.update(served_kw)
    return EvalConfig(policy="openai:scripted-model", tasks=str(task_dir), initializers=["random"],
                      env=EnvConfig(image_size=32, max_turns=4), served=ServedConfig(**s), report_samples=0)


@pytest.fixture(scope="module")
def expert_run(task_dir):
    """The expert's episodes on the two test tasks (its texts are what the scripted server replies)."""
    return evaluate(EvalConfig(policy="expert", tasks=str(task_dir), initializers=["random"],
                               env=EnvConfig(image_size=32, max_turns=4), report_samples=0), progress=False)["episodes"]


def _same_episode(a: dict, b: dict) -> None:
    for key in ("task_id", "initializer", "seed", "actions", "action_info", "final_pose", "final_metrics", "reward",
                "turns", "stopped", "invalid_actions"):
        assert a[key] == b[key], key


# --------------------------------------------------------------------------------------------------
# messages and backoff


def test_messages_fill_each_image_part_with_the_next_image_and_keep_turns_as_text(tasks):
    env = make_env(EnvConfig(image_size=32, invalid_action="reject"))
    try:
        obs, _ = env.reset(seed=0, options={"task": tasks[0]})
        obs2, *_ = env.step("not an action")
        conv = env.unwrapped.conversation([obs, obs2], ["not an action"])
    finally:
        env.close()
    images = conv["images"]
    out = openai_messages(conv["messages"], images)
    assert [m["role"] for m in out] == ["system", "user", "assistant", "user"]
    assert out[0]["content"] == conv["messages"][0]["content"][0]["text"]
    assert out[2] == {"role": "assistant", "content": "not an action"}
    sent = [p for m in out if m["role"] == "user" for p in m["content"] if p["type"] == "image_url"]
    assert len(sent) == len(images) > 2
    for part, im in zip(sent, images):  # the PNG decodes to exactly that image, in order
        url = part["image_url"]["url"]
        assert url.startswith("data:image/png;base64,")
        from PIL import Image

        got = np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))))
        assert np.array_equal(got, np.asarray(im))
    texts = [p["text"] for p in out[3]["content"] if p["type"] == "text"]
    assert texts == [conv["messages"][3]["content"][0]["text"]]
    with pytest.raises(PolicyError, match="images for"):
        openai_messages(conv["messages"], images[:-1] + images)
    with pytest.raises(PolicyError, match="more image parts"):
        openai_messages(conv["messages"], images[:-1])


def test_backoff_doubles_up_to_the_cap_with_jitter_and_honours_retry_after():
    import random

    cfg = ServedConfig(backoff_s=0.5, backoff_max_s=3.0)
    got = [backoff_delay(i, cfg, random.Random(7)) for i in (1, 2, 3, 4, 5)]
    u = random.Random(7).uniform(0.5, 1.0)  # the same draw for every call (fresh rng each)
    assert got == pytest.approx([0.5 * u, 1.0 * u, 2.0 * u, 3.0 * u, 3.0 * u])
    rng = random.Random(3)
    draws = [backoff_delay(1, cfg, rng) for _ in range(200)]
    assert 0.25 <= min(draws) < 0.3 and 0.47 < max(draws) <= 0.5  # jittered within [0.5, 1] x 0.5
    assert backoff_delay(1, cfg, random.Random(0), retry_after=2.0) == 2.0
    assert backoff_delay(1, cfg, random.Random(0), retry_after=60.0) == 3.0


# --------------------------------------------------------------------------------------------------
# retries, transport failures, refusals, malformed replies (scripted server)


def test_503s_are_retried_with_backoff_and_the_episode_completes(task_dir, expert_run, monkeypatch):
    delays = []
    real = served.backoff_delay
    monkeypatch.setattr(served, "backoff_delay", lambda *a, **k: delays.append(a[0]) or real(*a, **k))
    a, b = expert_run
    script = [503, 503, 503, *a["actions"], 502, "garbage, not an action"]
    with ScriptedServer(script) as srv:
        result = evaluate(served_cfg(task_dir, srv.url, concurrency=1), progress=False)
    assert srv.statuses == [503, 503, 503] + [200] * len(a["actions"]) + [502, 200]
    assert delays == [1, 2, 3, 1]  # the retry numbers of each backoff
    ep1, ep2 = result["episodes"]
    _same_episode(ep1, a)  # the expert's texts, served: the same episode and reward
    assert [t["attempts"] for t in ep1["turn_log"]] == [4] + [1] * (len(a["actions"]) - 1)
    assert [t["reply"] for t in ep1["turn_log"]] == a["actions"]
    assert ep2["actions"] == ["garbage, not an action"] and ep2["invalid_actions"] == 1 and ep2["reward"] == 0.0
    assert ep1["reward"] > 0.5  # mixed rewards: the env's, for these replies
    # prompt_tokens = image parts the server saw: the conversation grows with every observation's images
    n_img = [t["prompt_tokens"] for t in ep1["turn_log"]]
    assert n_img[0] > 0 and all(n_img[i + 1] > n_img[i] for i in range(len(n_img) - 1))
    assert result["meta"]["served"]["retries"] == 4 and result["meta"]["transport_failures"] == 0


def test_a_request_failing_every_retry_is_a_transport_failure_left_out_of_the_scores(task_dir, expert_run, tmp_path):
    a, _ = expert_run
    with ScriptedServer([*a["actions"]]) as srv:  # the second episode: 503 for ever
        result = evaluate(served_cfg(task_dir, srv.url, max_retries=2), progress=False)
    assert srv.statuses[len(a["actions"]):] == [503, 503, 503]
    ok, failed = result["episodes"]
    _same_episode(ok, a)
    assert failed["transport_error"].startswith("InternalServerError (HTTP 503)")
    assert "after 3 attempt(s)" in failed["transport_error"]
    assert failed["turns"] == 0 and "reward" not in failed and failed["task_id"] == expert_run[1]["task_id"]
    assert result["meta"]["transport_failures"] == 1 and result["meta"]["num_episodes"] == 2
    rows = write_outputs(result, tmp_path, report=True)
    after = rows["random"]["after"]
    assert after["n"] == 1 and after["mean_reward"] == ok["reward"] and after["mean_turns"] == ok["turns"]
    assert "1 episode(s) got no answer from the server" in (tmp_path / "results.md").read_text()
    page = (tmp_path / "report.html").read_text()
    assert "Transport failures (1, not scored)" in page and "after 3 attempt(s)" in page
    from trainers.evaluate import combine_markdown

    rows = [line for line in combine_markdown([tmp_path]).splitlines() if "openai:" in line]
    assert rows and rows[0].startswith("| random | openai:scripted-model (1 transport failure not scored) | 1 |")


def test_a_transport_failure_runs_again_on_resume_and_only_it(task_dir, expert_run, tmp_path):
    a, b = expert_run
    journal = tmp_path / "episodes.partial.jsonl"
    with ScriptedServer([*a["actions"]]) as srv:
        first = evaluate(served_cfg(task_dir, srv.url, max_retries=0), progress=False, journal=journal)
    assert "transport_error" in first["episodes"][1]
    with ScriptedServer([*b["actions"]]) as srv:  # healthy now: only episode 2 is asked for
        second = evaluate(served_cfg(task_dir, srv.url, max_retries=0), progress=False, journal=journal)
    assert srv.statuses == [200] * len(b["actions"])
    assert second["meta"]["resumed_episodes"] == 1 and second["meta"]["transport_failures"] == 0
    _same_episode(second["episodes"][0], a)
    _same_episode(second["episodes"][1], b)


def test_a_refused_key_stops_the_run(task_dir, tmp_path, capsys):
    with ScriptedServer([401]) as srv:
        with pytest.raises(ServedError, match=r"AuthenticationError \(HTTP 401\)"):
            evaluate(served_cfg(task_dir, srv.url), progress=False)
        assert srv.statuses == [401]  # not retried
    with ScriptedServer([401]) as srv:  # the CLI: an error line, exit status 2, the journal kept for a resume
        code = main(["--policy", "openai:m", "--tasks", str(task_dir), "--initializer", "random", "--image-size", "32",
                     "--base-url", srv.url, "--api-key", "k", "--no-progress", "--out", str(tmp_path)])
    assert code == 2 and "the server refused the run" in capsys.readouterr().err
    assert (tmp_path / "episodes.partial.jsonl").is_file() and not (tmp_path / "results.json").exists()


def test_the_cli_takes_the_url_from_the_env_and_never_writes_the_key(task_dir, expert_run, tmp_path, monkeypatch):
    a, b = expert_run
    with ScriptedServer([*a["actions"], *b["actions"]]) as srv:
        monkeypatch.setenv("OPENAI_BASE_URL", srv.url)
        monkeypatch.delenv("OPENAI_API_KEY", raising=False)
        code = main(["--policy", "openai:m", "--tasks", str(task_dir), "--initializer", "random", "--image-size", "32",
                     "--max-turns", "4", "--api-key", "secret-k", "--concurrency", "2", "--max-tokens", "77",
                     "--no-progress", "--out", str(tmp_path)])
    assert code == 0 and set(srv.keys) == {"Bearer secret-k"}
    assert {r["max_completion_tokens"] for r in srv.requests} == {77} and {r["model"] for r in srv.requests} == {"m"}
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert meta["config"]["served"]["base_url"] == srv.url and meta["config"]["served"]["concurrency"] == 2
    assert meta["served"]["requests"] == len(srv.requests) > 2  # (two slots share the script: any split)
    for f in tmp_path.rglob("*"):
        assert not f.is_file() or b"secret-k" not in f.read_bytes(), f
    assert not (tmp_path / "episodes.partial.jsonl").exists()


def test_a_reply_without_text_is_the_envs_invalid_action_not_a_failure(task_dir, expert_run):
    a, b = expert_run
    with ScriptedServer([None, *b["actions"]]) as srv:
        ep1, ep2 = evaluate(served_cfg(task_dir, srv.url), progress=False)["episodes"]
    assert ep1["turn_log"][0]["malformed"] is True and ep1["turn_log"][0]["reply"] == ""
    assert ep1["actions"] == [""] and ep1["action_info"][0]["valid"] is False and ep1["reward"] == 0.0
    assert "transport_error" not in ep1
    _same_episode(ep2, b)
    assert [t["malformed"] for t in ep2["turn_log"]] == [False] * len(b["actions"])


def test_concurrent_slots_keep_each_episodes_turns_in_order(task_dir, expert_run):
    """Two slots against a server that answers by episode (known from its first observation's images): every
    episode gets its own replies, turn by turn, and the results come back in task order."""
    from trainers.episodes import initial_pose

    src = TaskSource(str(task_dir))
    first_obs = {}
    env = make_env(EnvConfig(image_size=32, max_turns=4))
    try:
        for k, e in enumerate(expert_run):
            x0, name = initial_pose(src[k], k, "random", 0)
            obs, _ = env.reset(seed=e["seed"], options={"task": src[k].with_initial(x0, name)})
            first_obs[tuple(map(served.png_data_url, env.unwrapped.conversation([obs], [])["images"]))] = k
    finally:
        env.close()
    assert len(first_obs) == 2
    turn = [0, 0]

    def respond(body):
        first_user = next(m for m in body["messages"] if m["role"] == "user")
        k = first_obs[tuple(p["image_url"]["url"] for p in first_user["content"] if p["type"] == "image_url")]
        turn[k] += 1
        return expert_run[k]["actions"][turn[k] - 1]

    with ScriptedServer(respond=respond) as srv:
        result = evaluate(served_cfg(task_dir, srv.url, concurrency=2), progress=False)
    assert turn == [len(e["actions"]) for e in expert_run]
    for got, want in zip(result["episodes"], expert_run):
        _same_episode(got, want)
        assert [t["reply"] for t in got["turn_log"]] == want["actions"]


# --------------------------------------------------------------------------------------------------
# transformers serve with the tiny VLM


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def tiny_server(tmp_path_factory):
    """``transformers serve DIR`` on a free localhost port (CPU), stopped after the module's tests."""
    from trainers.tiny import build_tiny_vlm

    model = build_tiny_vlm(tmp_path_factory.mktemp("tiny_vlm") / "tiny")
    exe = Path(sys.executable).parent / "transformers"
    if not exe.is_file():
        pytest.fail(f"no transformers CLI beside {sys.executable}: pip install -e '.[test]' (transformers[serving])")
    port = _free_port()
    log = open(tmp_path_factory.mktemp("serve_log") / "serve.log", "w+")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([str(exe), "serve", str(model), "--host", "127.0.0.1", "--port", str(port),
                             "--device", "cpu", "--log-level", "warning"], stdout=log, stderr=subprocess.STDOUT, env=env)
    url = f"http://127.0.0.1:{port}/v1"
    try:
        deadline = time.monotonic() + 180
        while True:
            if proc.poll() is not None:
                log.seek(0)
                pytest.fail(f"transformers serve exited with {proc.returncode}:\n{log.read()[-3000:]}")
            try:
                with urllib.request.urlopen(url + "/models", timeout=5) as r:
                    ids = [m["id"] for m in json.loads(r.read())["data"]]
                break
            except OSError:
                if time.monotonic() > deadline:
                    pytest.fail("transformers serve did not answer within 180 s")
                time.sleep(0.5)
        yield url, ids[0]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


@pytest.mark.slow
def test_transformers_serve_tiny_vlm_records_usage_and_rewards_that_replay_exactly(tiny_server, tmp_path):
    url, model_id = tiny_server
    cfg = EvalConfig(policy=f"openai:{model_id}", tasks=str(REPO / "configs" / "eval" / "tiny_tasks.yaml"), num=3,
                     initializers=["random"], env=EnvConfig(image_size=56, max_turns=2, invalid_action="reject"),
                     served=ServedConfig(base_url=url, concurrency=2, max_tokens=24), report_samples=1)
    result = evaluate(cfg, progress=False)
    eps = result["episodes"]
    assert [e["index"] for e in eps] == [0, 1, 2] and all("transport_error" not in e for e in eps)
    source = TaskSource(cfg.tasks, num=3)
    env = make_env(cfg.env)
    try:
        for e in eps:
            log = e["turn_log"]
            assert e["turns"] == 2 == len(log)  # invalid replies are rejected, the episode goes on to the limit
            assert [t["reply"] for t in log] == e["actions"]
            for t in log:
                assert t["reply"].strip() and t["prompt_tokens"] > 0 and t["completion_tokens"] > 0
                assert t["latency_s"] > 0 and t["attempts"] == 1
            assert log[1]["prompt_tokens"] > log[0]["prompt_tokens"]  # turn 2 carries turn 1 and its images
            rep = run_episode(env, ScriptedPolicy(e["actions"]), source[e["index"]], PoseState.from_dict(e["initial_pose"]),
                              e["initializer"], e["seed"])
            assert rep["reward"] == e["reward"] and rep["action_info"] == e["action_info"]
            assert rep["final_metrics"] == e["final_metrics"] and rep["final_pose"] == e["final_pose"]
    finally:
        env.close()
    summary = result["meta"]["served"]
    assert summary["requests"] == 6 and summary["prompt_tokens"] == sum(t["prompt_tokens"] for e in eps for t in e["turn_log"])
    # greedy decoding: one slot gives the same replies as two
    one = evaluate(dataclasses.replace(cfg, served=ServedConfig(base_url=url, concurrency=1, max_tokens=24)),
                   progress=False)["episodes"]
    assert [e["actions"] for e in one] == [e["actions"] for e in eps]
    write_outputs(result, tmp_path)
    page = (tmp_path / "report.html").read_text()
    shown = [t for e in eps for t in e["turn_log"]
             if f"reply: {t['prompt_tokens']} prompt + {t['completion_tokens']} completion tokens" in page]
    assert len(shown) >= 2 and all(html.escape(t["reply"]) in page for t in shown)
    assert json.loads((tmp_path / "results.json").read_text())["initializers"]["random"]["after"]["n"] == 3
