"""Throughput and latency of llmctrl's reward, three ways, on the same batches:

1. `llmctrl serve-reward` over loopback HTTP (POST /v1/reward), at 1 and 32 concurrent clients;
2. the Python package's `llmctrl.reward()` called in-process (when `llmctrl` is importable);
3. a pure-Python reward that parses the controls and simulates them with
   `scipy.integrate.solve_ivp` (RK45, rtol 1e-8, atol 1e-10, one call per zero-order-hold
   step), the approach of the peer's TRL reward (shared/peer-bench/bench_rk45.py), when scipy
   is importable. It only simulates: no expert solve, no reference costs, one number per
   answer (-|s_N| to the origin), so it does less work than llmctrl's five components.

Usage:
  python3 scripts/bench_reward.py [--bin target/release/llmctrl | --url http://HOST:PORT]
      [--system detumbling] [--batches 8,64] [--clients 1,32] [--seconds 5] [--json]

Batches are GRPO groups of G = 8 completions per start (a batch of 8 holds one start, 64 hold
eight), so llmctrl solves the expert once per start, as a GRPO step would. Each completion is
a reasoning paragraph and 10 random controls within the bounds (seeded), in the format the
model writes. Every level cycles through 16 different batches. Latency is one request's (or
call's) wall time; requests per second count whole batches over the level's wall time.
Standard library only for the HTTP part; each client keeps one connection open.
"""

import argparse
import http.client
import json
import os
import random
import re
import statistics
import subprocess
import sys
import threading
import time
from urllib.parse import urlparse

REASONING = (
    "The state is away from the target, so the first controls push against the error while the "
    "later ones brake to arrive without overshoot. The dominant axis moves fastest and gets the "
    "largest early effort; the coupling between the axes is small at these rates, so each axis "
    "can be treated nearly on its own. The cost weighs the state ten times more at the end than "
    "during the horizon, which favours a decisive start and a gentle finish. The bounds leave "
    "room, so no control saturates, and the effort stays moderate to keep the control term of "
    "the cost small. The expected behaviour is a smooth, monotone decay of the error to near "
    "zero at the final time."
)

#: Control bounds and dimension of the systems this script writes answers for.
SYSTEMS = {
    "double_integrator": (1, 3.0),
    "van_der_pol": (1, 3.0),
    "detumbling": (3, 4.0),
}


def percentile(xs, q):
    if not xs:
        return float("nan")
    xs = sorted(xs)
    k = (len(xs) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def answer(rng, m, u_max):
    rows = [[rng.uniform(-u_max, u_max) for _ in range(m)] for _ in range(10)]
    if m == 1:
        controls = ", ".join(f"{r[0]:.3f}" for r in rows)
    else:
        controls = "\n".join("[" + ", ".join(f"{x:.3f}" for x in r) + "]" for r in rows)
    return f"<REASONING>\n{REASONING}\n</REASONING>\n<CONTROLS>\n{controls}\n</CONTROLS>"


def batches(system, size, count=16, group=8, seed=0):
    """`count` batches of `size` completions, `group` per start."""
    m, u_max = SYSTEMS[system]
    rng = random.Random(seed)
    out = []
    for _ in range(count):
        states, texts = [], []
        for _ in range(max(1, size // group)):
            s0 = [round(rng.uniform(-0.9, 0.9), 4) for _ in range(2 if m == 1 else 3)]
            for _ in range(min(group, size)):
                states.append(s0)
                texts.append(answer(rng, m, u_max))
        out.append((states, texts))
    return out


def timed(fn, work, clients, seconds):
    """Runs `fn(item)` on `work` items from `clients` threads for `seconds`; latencies."""
    lat, errors = [], []
    lock = threading.Lock()
    stop = time.perf_counter() + seconds
    counter = [0]

    def client():
        state = {}
        while time.perf_counter() < stop:
            with lock:
                i = counter[0]
                counter[0] += 1
            t0 = time.perf_counter()
            try:
                fn(work[i % len(work)], state)
            except Exception as e:  # noqa: BLE001 - counted and reported
                with lock:
                    errors.append(str(e))
                continue
            with lock:
                lat.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return lat, errors, time.perf_counter() - t0


def row(kind, size, clients, lat, errors, wall):
    n = len(lat)
    return {
        "kind": kind,
        "batch": size,
        "clients": clients,
        "batches": n,
        "errors": len(errors),
        "first_error": errors[0] if errors else None,
        "wall_s": wall,
        "batches_per_s": n / wall if wall > 0 else float("nan"),
        "completions_per_s": n * size / wall if wall > 0 else float("nan"),
        "latency_p50_ms": 1e3 * percentile(lat, 0.5),
        "latency_p99_ms": 1e3 * percentile(lat, 0.99),
    }


def http_post(url, system):
    u = urlparse(url)

    def post(item, state):
        states, texts = item
        body = json.dumps({"system": system, "states": states, "completions": texts})
        for attempt in range(2):
            conn = state.get("conn")
            if conn is None:
                conn = state["conn"] = http.client.HTTPConnection(u.hostname, u.port or 80, timeout=600)
            try:
                conn.request("POST", "/v1/reward", body, {"Content-Type": "application/json"})
                resp = conn.getresponse()
                data = resp.read()
            except (http.client.HTTPException, OSError):
                # The server closed an idle keep-alive connection: open a fresh one, once.
                conn.close()
                state.pop("conn", None)
                if attempt == 1:
                    raise
                continue
            if resp.status != 200:
                raise RuntimeError(f"HTTP {resp.status}: {data[:300]!r}")
            if len(json.loads(data)["rewards"]) != len(texts):
                raise RuntimeError("wrong number of rewards")
            return

    return post


def start_server(binary, system):
    p = subprocess.Popen(
        [binary, "serve-reward", "--port", "0", "--system", system],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in p.stderr:
        if line.startswith("listening on "):
            threading.Thread(target=lambda: [None for _ in p.stderr], daemon=True).start()
            return p, line.split()[-1].strip()
    raise SystemExit("serve-reward ended before listening")


# ---------------------------------------------------------------- the pure-Python reward
_NUM = re.compile(r"-?\d+(?:\.\d+)?")


def scipy_reward(system):
    """The peer's reward: regex-parse the controls, clip, simulate each ZOH step with
    solve_ivp; -|s_N|."""
    import numpy as np
    from scipy.integrate import solve_ivp

    m, u_max = SYSTEMS[system]
    if system == "detumbling":
        J1, J2, J3 = 14.0, 10.0, 8.0
        dt = 0.5

        def rhs(t, w, u):
            w1, w2, w3 = w
            return [((J2 - J3) * w2 * w3 + u[0]) / J1, ((J3 - J1) * w3 * w1 + u[1]) / J2,
                    ((J1 - J2) * w1 * w2 + u[2]) / J3]
    elif system == "double_integrator":
        dt = 0.5

        def rhs(t, s, u):
            return [s[1], u[0]]
    else:
        dt = 0.5

        def rhs(t, s, u):
            return [s[1], (1.0 - s[0] ** 2) * s[1] - s[0] + u[0]]

    def parse(text):
        mt = re.search(r"<CONTROLS>(.*?)(?:</CONTROLS>|$)", text, re.S)
        vals = [float(x) for x in _NUM.findall(mt.group(1) if mt else text)][: 10 * m]
        vals += [0.0] * (10 * m - len(vals))
        return np.clip(np.array(vals).reshape(10, m), -u_max, u_max)

    def reward(item, state):
        states, texts = item
        out = []
        for s0, text in zip(states, texts):
            s = np.asarray(s0, float)
            for u in parse(text):
                s = solve_ivp(rhs, (0.0, dt), s, method="RK45", args=(u,), rtol=1e-8, atol=1e-10).y[:, -1]
            out.append(-float(np.linalg.norm(s)))
        return out

    return reward


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--bin", default="target/release/llmctrl", help="the llmctrl binary to start serve-reward from")
    ap.add_argument("--url", help="a running serve-reward (http://HOST:PORT) instead of starting one from --bin")
    ap.add_argument("--system", default="detumbling", choices=sorted(SYSTEMS))
    ap.add_argument("--batches", default="8,64", help="completions per batch, comma-separated")
    ap.add_argument("--clients", default="1,32", help="concurrent HTTP clients, comma-separated")
    ap.add_argument("--seconds", type=float, default=5.0, help="time per level")
    ap.add_argument("--json", action="store_true", help="print one JSON object per level")
    a = ap.parse_args()
    sizes = [int(x) for x in a.batches.split(",") if x.strip()]
    levels = [int(x) for x in a.clients.split(",") if x.strip()]
    work = {n: batches(a.system, n) for n in sizes}
    rows = []

    def report(r):
        rows.append(r)
        if a.json:
            print(json.dumps(r))
        else:
            print(
                f"{r['kind']:<22} {r['batch']:>5} {r['clients']:>7} {r['batches_per_s']:>9.1f} "
                f"{r['completions_per_s']:>9.0f} {r['latency_p50_ms']:>9.2f} {r['latency_p99_ms']:>9.2f} "
                f"{r['errors']:>6}"
            )
            if r["errors"]:
                print(f"first error: {r['first_error']}", file=sys.stderr)
        sys.stdout.flush()

    if not a.json:
        print(f"system {a.system}; {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} at the start")
        print(f"{'reward':<22} {'batch':>5} {'clients':>7} {'batch/s':>9} {'compl/s':>9} {'p50 ms':>9} {'p99 ms':>9} {'errors':>6}")

    server = None
    url = a.url
    if url is None:
        server, url = start_server(a.bin, a.system)
    try:
        post = http_post(url, a.system)
        for n in sizes:
            for _ in range(3):
                post(work[n][0], {})
            for c in levels:
                report(row("serve-reward (HTTP)", n, c, *timed(post, work[n], c, a.seconds)))
    finally:
        if server is not None:
            server.terminate()
            server.wait(timeout=60)

    try:
        import llmctrl
    except ImportError as e:
        print(f"llmctrl.reward(): skipped, the package is not importable ({e}); see crates/python/ci.sh", file=sys.stderr)
    else:
        for n in sizes:
            def call(item, state):
                llmctrl.reward(a.system, item[0], item[1], progress=1.0)
            call(work[n][0], {})
            report(row("llmctrl.reward()", n, 1, *timed(call, work[n], 1, a.seconds)))

    try:
        reward = scipy_reward(a.system)
    except ImportError as e:
        print(f"scipy solve_ivp reward: skipped ({e})", file=sys.stderr)
    else:
        for n in sizes:
            reward(work[n][0], {})
            report(row("scipy solve_ivp (peer)", n, 1, *timed(reward, work[n], 1, a.seconds)))


if __name__ == "__main__":
    main()
