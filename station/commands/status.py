"""``station status [--json]``: what the running daemon is doing (exit 1 when none answers)."""

from __future__ import annotations

import argparse
import sys
import time

from station.cli import add_config_option
from station.config import config_from_args
from station.control import request
from station.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="show the running daemon's state",
                       description="Ask the daemon for its state; exit 1 when no daemon answers.")
    add_config_option(p)
    p.add_argument("--json", action="store_true", help="print the state dict (see station.state)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    reply = request(config.control_socket, {"op": "status"}, timeout_s=5.0)
    state = reply["state"]
    if args.json:
        print_json(sys.stdout, state)
        return 0
    scanner = state["scanner"]
    identity = scanner.get("identity") or {}
    lines = [
        f"state:    {state['state']} (for {time.time() - state['since_s']:.0f} s)",
        f"status:   {state['status']}",
        f"scanner:  {'connected ' + identity.get('model', '') + ' ' + identity.get('serial', '') if scanner['connected'] else 'missing: ' + str(scanner['problem'])}",
        f"head:     {state['head'] if state['head'] is not None else '(no versions yet)'}",
    ]
    if state.get("progress"):
        lines.append(f"progress: {state['progress']['done']}/{state['progress']['total']} views")
    timings = state.get("timings") or {}
    if timings.get("stage"):
        # Elapsed from the stage's start, now: the state may be a few seconds old.
        elapsed_s = time.time() - timings["started_at_s"] if timings.get("started_at_s") else timings["elapsed_s"]
        lines.append(f"stage:    {timings['stage']} for {elapsed_s:.1f} s")
    if timings.get("done_s"):
        lines.append("stages:   " + ", ".join(f"{k} {v:.2f} s" for k, v in timings["done_s"].items()))
    if state.get("last_error"):
        lines.append(f"last error: {state['last_error']}")
    print("\n".join(lines))
    return 0
