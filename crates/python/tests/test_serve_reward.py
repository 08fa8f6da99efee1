"""`llmctrl serve-reward` and the Python OpenRLHF adapter read the same rows the same way:
the server's `/get_reward` answer equals `llmctrl.openrlhf.reward_func` for the same queries,
prompts and labels, and `/v1/reward` equals `llmctrl.reward`."""

import json
import subprocess
import urllib.request

import pytest

import llmctrl
import llmctrl.openrlhf
from conftest import PENDULUM

DI = "double_integrator"


@pytest.fixture(scope="module")
def server(cli):
    p = subprocess.Popen(
        [cli.path, "serve-reward", "--port", "0", "--system", PENDULUM],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for line in p.stderr:
            if line.startswith("listening on "):
                yield line.split()[-1].strip()
                break
        else:
            pytest.fail("serve-reward ended before listening")
    finally:
        p.terminate()
        p.wait(timeout=30)


def post(url, body):
    req = urllib.request.Request(
        url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(req, timeout=60) as r:
        return json.loads(r.read())


def plain(x):
    return x.tolist() if hasattr(x, "tolist") else list(x)


def test_the_server_answers_openrlhf_as_the_adapter_does(server, monkeypatch):
    rows = llmctrl.openrlhf.dataset(DI, samples=10, seed=3, chat=False)
    recs = llmctrl.dataset(DI, samples=10, seed=3)["train"]
    prompts = [r["prompt"] for r in rows[:3]] + ["P"]
    responses = [recs[0]["completion"], recs[1]["completion"][:200], "nothing", recs[2]["completion"]]
    queries = [p + r for p, r in zip(prompts, responses)]
    # The server's first --system is the default of a bare label, as $LLMCTRL_SYSTEM is.
    labels = [r["label"] for r in rows[:3]] + ["0.2,-0.1"]
    monkeypatch.setenv("LLMCTRL_SYSTEM", PENDULUM)
    local = llmctrl.openrlhf.reward_func(queries, prompts, labels)
    remote = post(server + "/get_reward", {"query": queries, "prompts": prompts, "labels": labels})
    # float32 tensors when torch is importable, exact lists otherwise.
    assert plain(local["rewards"]) == pytest.approx(remote["rewards"], rel=1e-6)
    assert set(remote["extra_logs"]) == set(local["extra_logs"])
    for key, values in remote["extra_logs"].items():
        assert len(values) == len(queries)
        assert plain(local["extra_logs"][key]) == pytest.approx(values, rel=1e-6)


def test_the_batch_endpoint_equals_llmctrl_reward(server):
    recs = llmctrl.dataset(DI, samples=10, seed=3)["train"]
    states = [r["initial_state"] for r in recs[:4]]
    texts = [r["completion"] for r in recs[:4]]
    want = llmctrl.reward(DI, states, texts, progress=0.5)
    got = post(server + "/v1/reward", {"system": DI, "states": states, "completions": texts, "progress": 0.5})
    assert got["results"] == want
    assert got["rewards"] == [w["reward"]["total"] for w in want]
