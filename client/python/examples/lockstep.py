"""Lockstep from Python: pause the server, then step it one tick at a time and read each
state, then resume. Prints one JSON line per step.

    python examples/lockstep.py --namespace keel --steps 10 --particle 0
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

try:
    import keel
except ImportError:  # not installed: the package beside this folder
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import keel


def at_least_one(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text}: must be an integer >= 1")
    return n


def main(argv: list) -> int:
    ap = argparse.ArgumentParser(description="Pause, step and read each state, resume.")
    ap.add_argument("--namespace", default="keel")
    ap.add_argument("--steps", type=at_least_one, default=10)
    ap.add_argument("--particle", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=5.0)
    args = ap.parse_args(argv)
    try:
        with keel.Client(args.namespace, args.timeout) as c:
            paused = c.pause()
            # Resumed however this ends (Ctrl-C, an error): an interrupted run left the
            # server paused.
            try:
                # While paused, a wait for the state returns the current one at once.
                s = c.wait_state(args.timeout)
                if not 0 <= args.particle < s.particle_count:
                    print(f"lockstep: particle {args.particle} out of range", file=sys.stderr)
                    return 2
                for _ in range(args.steps):
                    st = c.step(1)  # answered when the tick is done; its state is published
                    s = c.wait_state_where(lambda s: s.steps == st.steps, args.timeout)
                    line = {
                        "step": s.steps,
                        "tick": s.tick,
                        "t": s.sim_time,
                        "paused": s.paused,
                        "position": s.positions[args.particle].tolist(),
                    }
                    print(json.dumps(line), flush=True)
            finally:
                try:
                    c.resume()
                except keel.KeelError:
                    pass  # the server is gone: nothing to resume
            print(f"lockstep: {args.steps} steps from step {paused.steps}", file=sys.stderr)
    except KeyboardInterrupt:
        print("lockstep: interrupted; the server is resumed", file=sys.stderr)
        return 130
    except keel.KeelError as e:
        print(f"lockstep: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
