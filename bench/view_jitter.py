#!/usr/bin/env python3
"""Measures what the live view costs the 100 Hz loop: `teleop` without a
view against `teleop --view PORT` with a Foxglove WebSocket client
(tests/python/foxglove_client.py) subscribed to every view topic for the
whole session, alternating, ROUNDS rounds each. Prints a Markdown table and
writes bench/runs/DATE-view-jitter.json.

usage: view_jitter.py [ROUNDS] [EPISODES]   (run from the repository root,
with the test venv's python: build/venv/bin/python bench/view_jitter.py)
"""
import datetime
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "target/release/dexbridge"
CLIENT = ROOT / "tests/python/foxglove_client.py"
TOPICS = ["/tf", "/scene", "/status", "/joints"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session(episodes: int, view_port):
    args = [str(BIN), "teleop", "--task", "lift", "--episodes", str(episodes), "--seed", "1",
            "--json", "--session", f"bench-view-{time.monotonic_ns()}"]
    args += ["--view", str(view_port)] if view_port else ["--no-view"]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def jitter(report) -> dict:
    j = report["latency"]["loop.jitter"]
    return {"count": j["count"], "p50_us": j["p50_us"], "p99_us": j["p99_us"], "max_us": j["max_us"]}


def with_view(episodes: int) -> dict:
    port = free_port()
    child = session(episodes, port)
    seconds = episodes * 3.0 + 5.0
    for _ in range(100):
        c = subprocess.run([sys.executable, str(CLIENT), f"ws://127.0.0.1:{port}", str(seconds), *TOPICS],
                           capture_output=True, text=True)
        if c.returncode == 0:
            break
        time.sleep(0.1)
    else:
        raise SystemExit(f"the view never accepted a connection: {c.stderr.strip()}")
    out, _ = child.communicate()
    report = json.loads(out)
    seen = json.loads(c.stdout)["topics"]
    return {"jitter": jitter(report), "view_updates": report["view"]["updates"],
            "client": {t: {"messages": seen.get(t, {}).get("count", 0),
                           "rate_hz": round(seen.get(t, {}).get("rate_hz", 0.0), 1)} for t in TOPICS}}


def main() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()
    now = datetime.datetime.now(datetime.timezone.utc)
    runs = []
    for r in range(1, rounds + 1):
        child = session(episodes, None)
        plain = jitter(json.loads(child.communicate()[0]))
        runs.append({"round": r, "no_view": plain, **with_view(episodes)})
    fmt = lambda j: f"{j['p50_us']:.0f} / {j['p99_us']:,.0f} / {j['max_us']:,.0f}"
    print("| round | loop jitter p50 / p99 / max, no view (µs) | with view + client (µs) | updates sent | client's `/tf` rate |")
    print("|---|---|---|---|---|")
    for run in runs:
        print(f"| {run['round']} | {fmt(run['no_view'])} | {fmt(run['jitter'])} | {run['view_updates']} "
              f"| {run['client']['/tf']['rate_hz']} Hz |")
    out = ROOT / "bench/runs" / f"{now:%Y-%m-%d}-view-jitter.json"
    out.write_text(json.dumps({
        "date": f"{now:%Y-%m-%d}", "time_utc": f"{now:%H:%M}", "commit": commit, "build": "release",
        "command": f"bench/view_jitter.py {rounds} {episodes}", "rounds": runs}, indent=2) + "\n")
    print(f"\nwritten: {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
