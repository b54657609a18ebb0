#!/usr/bin/env python3
"""Refreshes BENCHMARKS.md's Reliability section (`make reliability`).

Runs the fault tests with larger loops; each writes its figures as JSON into
a folder (DEXBRIDGE_FIGURES). This script collects them into
bench/runs/DATE-reliability.json and rewrites the section of BENCHMARKS.md
between its two markers. Standard library only.
"""
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- reliability:begin -->", "<!-- reliability:end -->"
# Test-name filters of the tests that report figures.
TESTS = [
    "fuzz::",
    "a_crafted_mcap_record_length",
    "dataset_info_refuses_every_crafted_file",
    "dataset_kill9_recorder",
    "teleop_faults::",
    "checkpoint_hostile::",
]


def cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def run_tests(folder: str, cases: str) -> None:
    env = dict(os.environ, DEXBRIDGE_FIGURES=folder, DEXBRIDGE_FUZZ_CASES=cases)
    cmd = ["cargo", "test", "--workspace", "--", *TESTS]
    print("+", " ".join(cmd), f"(DEXBRIDGE_FUZZ_CASES={cases})", flush=True)
    subprocess.run(cmd, cwd=ROOT, env=env, check=True)


def cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def render(f: dict, meta: dict) -> str:
    out = [
        "## Reliability",
        "",
        f"Refreshed by `make reliability` on {meta['date']} ({meta['machine']}, "
        f"commit {meta['commit']}, `DEXBRIDGE_FUZZ_CASES={meta['cases']}`; "
        "`make test` runs the same tests with small loops). Raw figures: "
        f"[bench/runs/{meta['file']}](bench/runs/{meta['file']}).",
        "",
        "| check | runs | outcome | goal | met? |",
        "|---|---|---|---|---|",
    ]
    z = f.get("fuzz_frames")
    if z:
        kinds = ", ".join(f"{k} {v}" for k, v in z["hostile_by_kind"].items())
        out.append(
            f"| frames fuzzed (decoder + validator, both joint-name sets, binary) | "
            f"{z['payloads']:,} payloads in {z['streams']} streams; hostile: {kinds} | "
            f"{z['panics']} panics; {z['accepted']:,} accepted, {z['dropped']:,} dropped; "
            f"{z['recoveries']} bursts recovered from, after {z['good_frames_to_recover_mean']:.1f} "
            f"good frames on average, {z['good_frames_to_recover_max']} at most | 0 panics; every burst "
            f"recovered within {z['recovery_bound']} good frames | "
            f"{'**met**' if z['panics'] == 0 and z['good_frames_to_recover_max'] <= z['recovery_bound'] else '**not met**'} |"
        )
    h = f.get("hostile_shm")
    if h:
        r = h["messages_rejected"]
        out.append(
            "| hostile shared-memory messages (another process publishing NaN, unknown-flag and "
            f"future-stamped frames and commands into a session) | {h['sent']:,} sent | "
            f"{r['non_finite']:,} non-finite, {r['unknown']:,} unknown, {r['future']:,} future dropped; "
            f"episode solved: {'yes' if h['solved'] else 'no'} | no panic, the session unaffected | "
            f"{'**met**' if h['solved'] else '**not met**'} |"
        )
    for key, what, outcome in [
        ("crafted_datasets", "crafted HDF5 datasets (`dataset info`)", "one-line error each, files unchanged"),
        ("crafted_mcap", "crafted MCAP logs (`--source mcap:`)", "one-line error each"),
    ]:
        c = f.get(key)
        if c:
            one_line = all("\n" not in str(v) for v in c.values())
            out.append(
                f"| {what} | {len(c)} files | {outcome} (listed below) | "
                f"a one-line error, no panic | {'**met**' if one_line else '**not met**'} |"
            )
    for key, what in [
        ("crafted_checkpoint_sidecars", "crafted checkpoint sidecars (load, load_meta, Policy::load)"),
        ("crafted_checkpoint_weights", "crafted checkpoint weights and optimiser files"),
    ]:
        c = f.get(key)
        if c:
            out.append(
                f"| {what} | {c['files']} files | {c['rejected_in_one_line']} rejected with a one-line "
                f"error naming the file and field, {c['panics']} panics | a one-line error, no panic | "
                f"{'**met**' if c['panics'] == 0 and c['rejected_in_one_line'] == c['files'] else '**not met**'} |"
            )
    k = f.get("kill9_dataset_recorder")
    if k:
        out.append(
            f"| `kill -9` of a dataset recorder | {k['kills']} kills ({k['kills_while_recording']} while "
            f"recording) | {k['episodes_verified_byte_for_byte']} episodes verified byte for byte, "
            f"{k['episodes_lost']} lost, {k['temporaries_left']} temporaries left | no finished episode "
            f"lost | {'**met**' if k['episodes_lost'] == 0 else '**not met**'} |"
        )
    c = f.get("kill9_checkpoint_saves")
    if c:
        out.append(
            f"| `kill -9` of `train bc` while it saves every epoch | {c['kills']} kills ({c['kills_mid_save']} "
            f"mid-save) | {c['checkpoints_checked']} checkpoints loaded, {c['inconsistent']} inconsistent, "
            f"the resumed run finishes | 0 inconsistent | "
            f"{'**met**' if c['inconsistent'] == 0 else '**not met**'} |"
        )
    s = f.get("stage_loss")
    if s:
        worst = max(v["others_ended_within_s"] for v in s.values())
        cases = "; ".join(f"{k}: {v['others_ended_within_s']:.2f} s" for k, v in s.items())
        out.append(
            f"| a stage process killed or stopped mid-session | {len(s)} sessions ({cases}) | the "
            f"other stages ended within {worst:.2f} s, with an error naming the lost stage | ≤ 1 s | "
            f"{'**met**' if worst <= 1.0 else '**not met**'} |"
        )
    d = f.get("full_disk")
    if d:
        out.append(
            f"| recorder on a full disk (file size limit during the session, lifted later) | "
            f"{d['episodes']} episodes | {d['kept_then_written']} kept in memory and written once "
            f"there was room; {d['in_dataset']} in the dataset | no finished episode lost | "
            f"{'**met**' if d['in_dataset'] == d['episodes'] else '**not met**'} |"
        )
    for key, what in [
        ("crafted_datasets", "Crafted datasets"),
        ("crafted_mcap", "Crafted MCAP logs"),
    ]:
        c = f.get(key)
        if c:
            out += ["", f"{what} and the error each gives:", "", "| file | error |", "|---|---|"]
            out += [f"| {cell(n)} | {cell(e)} |" for n, e in c.items()]
    return "\n".join(out)


def main() -> int:
    cases = sys.argv[1] if len(sys.argv) > 1 else "200"
    with tempfile.TemporaryDirectory() as folder:
        run_tests(folder, cases)
        figures = {p.stem: json.loads(p.read_text()) for p in sorted(Path(folder).glob("*.json"))}
    now = datetime.datetime.now(datetime.timezone.utc)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    name = f"{now:%Y-%m-%d}-reliability.json"
    meta = {
        "date": f"{now:%Y-%m-%d %H:%M} UTC",
        "machine": f"{cpu()}, {os.cpu_count()} CPUs",
        "commit": commit or "unknown",
        "cases": cases,
        "file": name,
    }
    run = {**meta, "command": "make reliability", "figures": figures}
    (ROOT / "bench" / "runs" / name).write_text(json.dumps(run, indent=2) + "\n")
    bench = ROOT / "BENCHMARKS.md"
    text = bench.read_text()
    section = f"{BEGIN}\n{render(figures, meta)}\n{END}"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        text = head + section + rest.split(END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    bench.write_text(text)
    print(f"BENCHMARKS.md: Reliability section refreshed; raw figures in bench/runs/{name}")
    missing = [k for k in ["fuzz_frames", "stage_loss", "kill9_dataset_recorder"] if k not in figures]
    if missing:
        print(f"missing figures: {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
