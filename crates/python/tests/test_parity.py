"""The package gives what the command gives for the same input: systems, rollouts, expert
solutions, prompts, decoded answers, reward components and J, datasets byte for byte, and the
evaluation summary of `llmctrl eval --completions`."""

import json

import pytest

import llmctrl
from conftest import PENDULUM, REPO, STARTS, state_text

SYSTEMS = list(STARTS)


def answers(system):
    """Answers of every kind from `system`'s start: a demonstration, the same cut short inside
    its controls, one without tags, and text with no numbers at all."""
    rec = llmctrl.dataset(system, samples=2, seed=11)["train"][0]
    demo = rec["completion"]
    return [demo, demo[: len(demo) - 25], demo.replace("<CONTROLS>", ""), "I would rather not."]


def test_systems_lists_what_the_command_lists(cli):
    assert llmctrl.systems() == cli.json("systems")["systems"]
    assert llmctrl.systems([PENDULUM, "detumbling"]) == cli.json(
        "systems", "--system", PENDULUM, "--system", "detumbling"
    )["systems"]


@pytest.mark.parametrize("system", SYSTEMS)
def test_expert_solves_as_the_command_does(cli, system):
    s0 = STARTS[system]
    assert llmctrl.expert(system, s0) == cli.json(
        "expert", "--system", system, "--state", state_text(s0)
    )


def test_expert_method_and_the_reference_value():
    # DESIGN.md §4: LQR from (0.5, -0.3) costs J = 0.71087.
    sol = llmctrl.expert("double_integrator", [0.5, -0.3], method="lqr")
    assert sol["method"] == "lqr"
    assert abs(sol["cost"] - 0.71087) < 1e-4


@pytest.mark.parametrize("system", SYSTEMS)
def test_simulate_rolls_out_as_the_command_does(cli, system, tmp_path):
    s0 = STARTS[system]
    controls = llmctrl.expert(system, s0)["controls"]
    # Perturbed, so the rollout is not the expert's own.
    controls = [[round(0.9 * u, 3) for u in row] for row in controls]
    path = tmp_path / "controls.json"
    path.write_text(json.dumps(controls))
    mine = llmctrl.simulate(system, s0, controls)
    assert mine == cli.json("simulate", "--system", system, "--state", state_text(s0), "--controls", path)
    # The CLI's texts are accepted too: the state as "0.5,-0.3", the controls as JSON.
    assert llmctrl.simulate(system, state_text(s0), json.dumps(controls)) == mine
    if len(controls[0]) == 1:
        assert llmctrl.simulate(system, s0, [row[0] for row in controls]) == mine


def test_a_relative_system_file_path_simulates_as_the_command_does(cli, monkeypatch):
    # The path as a user types it in the repository, for the package and the command alike.
    monkeypatch.chdir(REPO)
    system, s0 = "examples/systems/pendulum.toml", [0.3, -0.2]
    controls = [[4.0], [-2.5], [1.0], [0.0], [-1.0], [0.5], [0.25], [0.0], [-0.5], [0.0]]
    mine = llmctrl.simulate(system, s0, controls)
    theirs = cli.json(
        "simulate", "--system", system, "--state", state_text(s0), "--controls", "-", stdin=json.dumps(controls)
    )
    assert mine == theirs
    assert mine == llmctrl.simulate(PENDULUM, s0, controls)


@pytest.mark.parametrize("system", SYSTEMS)
def test_prompt_is_the_commands(cli, system):
    s0 = STARTS[system]
    mine = llmctrl.prompt(system, s0)
    theirs = cli.json("prompt", "--system", system, "--state", state_text(s0))
    assert {k: mine[k] for k in theirs} == theirs
    text = cli.run("prompt", "--system", system, "--state", state_text(s0)).stdout
    assert mine["text"] + "\n" == text


@pytest.mark.parametrize("system", ["double_integrator", "detumbling", PENDULUM])
def test_parse_decodes_as_the_command_does(cli, system):
    for text in answers(system):
        assert llmctrl.parse(system, text) == cli.json("parse", "--system", system, stdin=text)


@pytest.mark.parametrize("system", SYSTEMS)
def test_reward_components_and_cost_are_the_commands(cli, system):
    s0 = STARTS[system]
    texts = answers(system)
    for progress in (0.2, 0.9):
        batch = llmctrl.reward(system, [s0] * len(texts), texts, progress=progress)
        assert len(batch) == len(texts)
        for text, mine in zip(texts, batch):
            theirs = cli.json(
                "reward", "--system", system, "--state", state_text(s0), "--progress", progress, stdin=text
            )
            assert mine == theirs
    # The demonstration decodes and simulates; its J is the simulated one.
    demo = llmctrl.reward(system, [s0], texts[:1], progress=1.0)[0]["reward"]
    assert demo["parsed"] and demo["cost"] > 0


def test_reward_scores_each_row_from_its_own_state():
    system = "double_integrator"
    recs = llmctrl.dataset(system, samples=10, seed=4)["train"][:4]
    states = [r["initial_state"] for r in recs]
    texts = [r["completion"] for r in recs]
    batch = llmctrl.reward(system, states, texts, progress=1.0)
    one_by_one = [llmctrl.reward(system, [s], [t], progress=1.0)[0] for s, t in zip(states, texts)]
    assert batch == one_by_one
    # Each demonstration's J is the one its record annotates.
    for r, rec in zip(batch, recs):
        assert abs(r["reward"]["cost"] - rec["annotations"]["cost"]) < 1e-9


@pytest.mark.parametrize("system", ["double_integrator", PENDULUM])
def test_dataset_is_the_commands_byte_for_byte(cli, system, tmp_path):
    theirs, mine = tmp_path / "cli", tmp_path / "py"
    cli.json("data", "--system", system, "--samples", 12, "--seed", 5, "--out", theirs)
    data = llmctrl.dataset(system, samples=12, seed=5, out=str(mine))
    for split in ("train", "eval"):
        cli_bytes = (theirs / f"{split}.jsonl").read_bytes()
        assert (mine / f"{split}.jsonl").read_bytes() == cli_bytes
        assert data[split] == [json.loads(line) for line in cli_bytes.decode().splitlines()]
    assert len(data["train"]) + len(data["eval"]) == 12


@pytest.mark.parametrize("system", ["van_der_pol", PENDULUM])
def test_evaluate_is_eval_completions(cli, tmp_path, system):
    cli.json("data", "--system", system, "--samples", 40, "--seed", 2, "--out", tmp_path / "d")
    records = [json.loads(l) for l in (tmp_path / "d" / "eval.jsonl").read_text().splitlines()]
    assert len(records) == 4
    demo = records[0]["completion"]
    texts = [records[0]["completion"], demo[: len(demo) - 30], "no answer", records[3]["completion"]]
    comp = tmp_path / "c" / "completions.jsonl"
    comp.parent.mkdir()
    comp.write_text("".join(json.dumps({"record_id": r["id"], "completion": t}) + "\n" for r, t in zip(records, texts)))
    out = tmp_path / "e"
    theirs = cli.json("eval", "--system", system, "--data", tmp_path / "d", "--completions", comp, "--out", out)
    mine = llmctrl.evaluate(system, records, texts, source=str(comp))
    assert mine["summary"] == theirs["summary"]
    per_state = [json.loads(l) for l in (out / "per_state.jsonl").read_text().splitlines()]
    assert mine["per_state"] == per_state
    row = {c["name"]: c for c in mine["summary"]["controllers"]}["completions"]
    assert row["parse_success"] == 0.5 and row["format_compliance"] == 0.5
    # Bare states: the records, expert plans and prompts are made here, with the same metrics.
    bare = llmctrl.evaluate(system, [r["initial_state"] for r in records], texts, source=str(comp))
    metrics = lambda ev: [(r["controller"], r["metrics"]) for r in ev["per_state"]]
    assert metrics(bare) == metrics(mine)
    # With `out`, the files `llmctrl report` reads, as `eval` writes them.
    llmctrl.evaluate(system, records, texts, source=str(comp), out=str(tmp_path / "e2"))
    assert (tmp_path / "e2" / "per_state.jsonl").read_bytes() == (out / "per_state.jsonl").read_bytes()
    assert json.loads((tmp_path / "e2" / "summary.json").read_text()) == theirs["summary"]
    if system.endswith(".toml"):
        # The copy `llmctrl report` rebuilds a system file from.
        assert (tmp_path / "e2" / "system.toml").read_bytes() == (out / "system.toml").read_bytes()
