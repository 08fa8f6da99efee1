#!/usr/bin/env python3
"""The table of docs/robustness.md for one system's sweep: final error mean (J/J* mean in
brackets) of the expert, the model and the model behind the shield, open loop and closed
loop K = 5 and K = 1, at each plant.

usage: python3 scripts/robustness_table.py SWEEP_DIR MODEL [PLANT ...]

SWEEP_DIR holds one `llmctrl eval` output directory per plant and loop, named
`<plant>_k<open|5|1>` (as the loop in docs/robustness.md writes them); the plants default to
every prefix found: nominal, then `*_small`, then the rest.
"""
import json
import os
import sys


def summary(d):
    with open(os.path.join(d, "summary.json")) as f:
        return json.load(f)


def cell(s, name):
    for c in s["controllers"]:
        if c["name"] == name:
            fe = (c.get("final_error") or {}).get("mean")
            cr = (c.get("cost_ratio") or {}).get("mean")
            if fe is None:
                return "–"
            text = f"{fe:.3g} ({cr:.3g})" if cr is not None else f"{fe:.3g}"
            rate = c.get("shield_rate")
            if rate is not None:
                text += f", {100 * rate:.0f} %"
            return text
    return "–"


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    root, model = sys.argv[1], sys.argv[2]
    plants = sys.argv[3:]
    if not plants:
        found = sorted({e.rsplit("_k", 1)[0] for e in os.listdir(root) if "_k" in e and os.path.isdir(os.path.join(root, e))})
        order = lambda p: (p != "nominal", not p.endswith("small"), p)
        plants = sorted(found, key=order)
    print("| plant | controller | open loop | closed loop K = 5 | closed loop K = 1 |")
    print("|---|---|---|---|---|")
    for p in plants:
        loops = []
        for k in ["open", "5", "1"]:
            d = os.path.join(root, f"{p}_k{k}")
            loops.append(summary(d) if os.path.isfile(os.path.join(d, "summary.json")) else None)
        for name, label in [("expert", "expert"), (model, f"{model} model"), (f"{model}+shield", f"{model} + shield")]:
            cells = [cell(s, name) if s else "(not run)" for s in loops]
            print(f"| {p} | {label} | " + " | ".join(cells) + " |")
    zero = [cell(s, "zero") for s in [summary(os.path.join(root, "nominal_kopen"))]] if os.path.isdir(os.path.join(root, "nominal_kopen")) else []
    if zero:
        print(f"\nZero control on the nominal plant: {zero[0]}.")


if __name__ == "__main__":
    try:
        main()
    except BrokenPipeError:
        # A reader that closed the pipe (`| head`) has what it wanted.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
