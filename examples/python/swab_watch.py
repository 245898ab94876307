#!/usr/bin/env python3
"""Watch a Swabfleet fleet from Python: every cell's status and its live telemetry.

    python3 -m venv .venv && .venv/bin/pip install eclipse-zenoh==1.10.2
    swabctl demo --listen tcp/127.0.0.1:7447 --pace 1 &
    .venv/bin/python examples/python/swab_watch.py --connect tcp/127.0.0.1:7447

The messages are the JSON documents described by docs/schemas/ (AgentStatus.json, TelemetrySample.json).
Each put also carries the sender's ed25519 seal in its Zenoh attachment (docs/protocols.md, "Seals"); this
watcher prints the bodies WITHOUT verifying the seals, so what it prints is what was sent, not proof of who
sent it.
"""

import argparse
import json
import sys
import threading
import time

import zenoh


def describe_state(state):
    """A status's `state` (internally tagged: {"state": "idle" | "busy" | "faulted", ...}) in one phrase."""
    kind = state.get("state")
    if kind == "busy":
        task = state["task"]
        return f"busy with {task['task_id']} (attempt {task['attempt']})"
    if kind == "faulted":
        return f"FAULTED: {state['fault']} -- next: {state.get('next_step') or 'see the operator manual'}"
    return kind or "unknown"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True, help="Zenoh endpoint of the fleet, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--plant", default="*", help="only this plant (default: every plant)")
    ap.add_argument("--seconds", type=float, default=0, help="stop after this long (0: until Ctrl-C)")
    ap.add_argument(
        "--until-telemetry",
        type=int,
        default=0,
        help="stop once this many telemetry samples and a status arrived; exit 1 if they did not in time",
    )
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")

    lock = threading.Lock()
    seen = {"status": 0, "telemetry": 0}
    done = threading.Event()

    def count(kind):
        with lock:
            seen[kind] += 1
            if args.until_telemetry and seen["status"] > 0 and seen["telemetry"] >= args.until_telemetry:
                done.set()

    def on_status(sample):
        s = json.loads(sample.payload.to_bytes())
        print(
            f"status    {s['plant']}/{s['cell']}: {describe_state(s['state'])}, "
            f"queue {s['queue_len']}/{s['queue_capacity']}, "
            f"bundle {s['bundle']['version'] if s.get('bundle') else 'none'}",
            flush=True,
        )
        count("status")

    def on_telemetry(sample):
        t = json.loads(sample.payload.to_bytes())
        centroid = t.get("centroid_error_mm")
        print(
            f"telemetry {t['plant']}/{t['cell']} {t['task']['task_id']} #{t['seq']} t={t['t_s']:.2f}s "
            f"{t['phase']}: force {t['force_n']:.2f} N (ref {t['force_ref_n']:.2f} N), roll {t['roll_rad']:.3f} rad"
            + (f", centroid error {centroid:.2f} mm" if centroid is not None else ""),
            flush=True,
        )
        count("telemetry")

    with zenoh.open(conf) as session:
        session.declare_subscriber(f"swab/{args.plant}/*/status", on_status)
        session.declare_subscriber(f"swab/{args.plant}/*/telemetry", on_telemetry)
        deadline = time.monotonic() + args.seconds if args.seconds > 0 else None
        try:
            while not done.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    break
                done.wait(0.2)
        except KeyboardInterrupt:
            pass
    with lock:
        print(f"seen {seen['status']} status and {seen['telemetry']} telemetry messages", flush=True)
        if args.until_telemetry and not done.is_set():
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
