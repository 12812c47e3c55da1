"""Issue 16: what recording costs a realtime multi-process swarm, and how big the file is.

Runs the same ``cbfswarm launch --clock realtime`` (32 agent processes + simulator +
coordinator by default, the project's default dt of 0.033 s and flags) with and without
``--record FILE``, alternating, ``--repeats`` times each, and reports the medians of what
the simulator measured (tick rate, pose -> command latency median and p99, missed
ticks) for both, the recording's size per minute of run, its messages per second and
what the recorder dropped. The recorder runs inside the launcher (one more subscriber on
its Zenoh session, one writer thread), as ``launch --record`` does.

    python -m benchmarks.record [--agents 32] [--seconds 20] [--repeats 3]

A third configuration records everything but the per-robot poses
(``--record-topics``): Zenoh sends nothing on a key nobody subscribes to, and a launched
simulator's ticks already carry every pose, so recording them costs the simulator one
message per robot per tick that would otherwise go nowhere.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from benchmarks._common import launch_realtime, write

DT_S = 0.033

CONFIGS: dict[str, list[str] | None] = {
    "plain": None,
    "recorded": [],
    # Everything but the per-robot poses, which the simulator's ticks repeat.
    "recorded-no-pose": [
        "--record-topics",
        "wheels,goal,goal_ack,status,desired,safe_velocity,alive,tick,cell",
    ],
}


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_once(
    agents: int, seconds: float, out: Path, record: Path | None, flags: list[str]
) -> dict[str, Any]:
    extra = [] if record is None else ["--record", str(record), *flags]
    cpu_before = _children_cpu_s()
    metrics = launch_realtime(agents, DT_S, int(seconds / DT_S), out, *extra)
    # The launcher waits for its children: this is the whole swarm's CPU time, the
    # figure a shared machine's load does not move much (wall-clock ones it does).
    cpu_s = _children_cpu_s() - cpu_before
    sim = metrics["simulator"]
    figures: dict[str, Any] = {
        "tick_rate_hz": sim["tick_rate_hz"],
        "latency_median_ms": 1e3 * (sim["latency_median_s"] or float("nan")),
        "latency_p99_ms": 1e3 * (sim["latency_p99_s"] or float("nan")),
        "missed_share": sim["missed_ticks"] / max(1, sim["ticks"] * agents),
        "ticks": sim["ticks"],
        "wall_time_s": metrics["wall_time_s"],
        "swarm_cpu_s": cpu_s,
        "swarm_cpu_ms_per_tick": 1e3 * cpu_s / max(1, sim["ticks"]),
    }
    if record is not None:
        from cbfswarm.experiments.recording import RECORDER_METADATA, open_recording

        recording = open_recording(record)
        recorder = recording.metadata[RECORDER_METADATA]
        duration_s = float(recorder["duration_s"])
        size_mib = record.stat().st_size / (1 << 20)
        figures.update(
            file_mib=size_mib,
            recorded_s=duration_s,
            mib_per_min=size_mib * 60.0 / duration_s,
            # Per minute of ticking: the recording also holds the startup (no ticks).
            mib_per_run_min=size_mib * 60.0 / (sim["ticks"] * DT_S),  # at the nominal rate
            messages=int(recorder["messages"]),
            messages_per_s=int(recorder["messages"]) / duration_s,
            dropped=int(recorder["dropped"]),
        )
    return figures


def _median(runs: list[dict[str, Any]], key: str) -> float:
    return float(statistics.median(run[key] for run in runs))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=20.0, help="run length (ticks x dt)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in CONFIGS}
    with tempfile.TemporaryDirectory(prefix="cbfswarm-bench-record-") as tmp:
        for repeat in range(args.repeats):
            for name, flags in CONFIGS.items():
                base = Path(tmp) / f"{name}-{repeat}"
                record = None if flags is None else base.with_suffix(".mcap")
                figures = run_once(args.agents, args.seconds, base, record, flags or [])
                runs[name].append(figures)
                print(f"{name:9s} #{repeat}: {figures}", file=sys.stderr, flush=True)
    keys = (
        "tick_rate_hz",
        "latency_median_ms",
        "latency_p99_ms",
        "missed_share",
        "swarm_cpu_s",
        "swarm_cpu_ms_per_tick",
    )
    summary = {name: {k: _median(r, k) for k in keys} for name, r in runs.items()}
    file_keys = ("mib_per_min", "mib_per_run_min", "messages_per_s", "dropped", "file_mib")
    for name, flags in CONFIGS.items():
        if flags is not None:
            summary[name].update({k: _median(runs[name], k) for k in file_keys})
    print(f"agents {args.agents}, {args.seconds:g} s of ticks, medians of {args.repeats} runs")
    print(f"{'':22s}" + "".join(f"{name:>18s}" for name in CONFIGS))
    for key in keys:
        print(f"{key:22s}" + "".join(f"{summary[name][key]:18.3f}" for name in CONFIGS))
    for name, flags in CONFIGS.items():
        if flags is None:
            continue
        rec = summary[name]
        print(
            f"{name}: {rec['mib_per_run_min']:.2f} MiB per minute of run at the nominal "
            f"rate ({rec['mib_per_min']:.2f} per minute recorded, startup included), "
            f"{rec['messages_per_s']:.0f} messages/s, dropped {rec['dropped']:.0f}"
        )
    path = write("record", {"args": vars(args), "summary": summary, "runs": runs})
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
