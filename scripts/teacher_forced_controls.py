#!/usr/bin/env python3
"""How well a model's controls read the plan line across a reasoning (docs/control-quality.md).

For the first N optimal demonstrations of a run's eval split, the model is teacher-forced
through the demonstration up to `<CONTROLS>` ("full"), and through the plan line alone
("compact"), and writes the controls greedily. Prints the mean |u - u*| of each: the gap is
what the distance between the plan line and the controls costs.

    python3 scripts/teacher_forced_controls.py RUN_DIR MODEL_DIR [N] [--bin PATH]
"""
import json
import subprocess
import sys


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--bin")]
    binary = "target/release/llmctrl"
    for a in sys.argv[1:]:
        if a.startswith("--bin="):
            binary = a.split("=", 1)[1]
    if len(args) < 2:
        sys.exit(__doc__)
    run, model = args[0], args[1]
    n = int(args[2]) if len(args) > 2 else 8
    recs = [json.loads(line) for line in open(f"{run}/data/eval.jsonl")]
    recs = [r for r in recs if r["strategy"] == "optimal"][:n]

    def generate(prompt):
        out = subprocess.run(
            [binary, "generate", "--model", model, "--prompt", prompt,
             "--greedy", "--max-tokens", "80", "--json"],
            capture_output=True, text=True)
        try:
            return json.loads(out.stdout)["text"]
        except (json.JSONDecodeError, KeyError):
            return ""

    def values(text):
        try:
            return [float(x) for x in text.split("</CONTROLS>")[0].replace("\n", "").split(",")
                    if x.strip()]
        except ValueError:
            return None

    errors = {"full": [], "compact": []}
    for r in recs:
        comp = r["completion"]
        head, tail = comp.split("<CONTROLS>\n", 1)
        want = [float(x) for x in tail.split("\n")[0].split(",")]
        plan = next(line for line in comp.split("\n") if line.startswith("Plan:"))
        forms = {
            "full": f"{r['prompt']}\n{head}<CONTROLS>\n",
            "compact": f"{r['prompt']}\n<REASONING>\n{plan}\n</REASONING>\n<CONTROLS>\n",
        }
        for name, prompt in forms.items():
            got = values(generate(prompt))
            if got and len(got) == len(want):
                errors[name].append(sum(abs(a - b) for a, b in zip(got, want)) / len(want))
    for name, e in errors.items():
        mean = sum(e) / len(e) if e else float("nan")
        print(f"{name:8s} parsed {len(e)} of {len(recs)}  mean |u - u*| {mean:.4f}")


if __name__ == "__main__":
    main()
