"""Drag a particle from a script: a constant force, or a mouse spring to a point, held for a
while (the client keeps the drag's lease alive while it waits), then released. Prints the
particle's position before and after as JSON.

    python examples/drag.py --namespace keel --particle 1000 --force 0,2,0 --for 2
    python examples/drag.py --namespace keel --particle 1000 --to 0,1,0 --stiffness 100 --for 2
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


def vec(s: str) -> tuple:
    v = tuple(float(x) for x in s.split(","))
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"`{s}`: give X,Y,Z")
    return v


def main(argv: list) -> int:
    ap = argparse.ArgumentParser(description="Drag a particle for a while, then release it.")
    ap.add_argument("--namespace", default="keel")
    ap.add_argument("--particle", type=int, required=True)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--force", type=vec, help="a constant force FX,FY,FZ in N")
    g.add_argument("--to", type=vec, help="a mouse spring's target X,Y,Z in m")
    ap.add_argument("--stiffness", type=float, default=None, help="1/s^2 (spring)")
    ap.add_argument("--for", dest="seconds", type=float, default=1.0)
    ap.add_argument("--timeout", type=float, default=5.0)
    args = ap.parse_args(argv)
    try:
        with keel.Client(args.namespace, args.timeout) as c:
            s = c.wait_state(args.timeout)
            if not 0 <= args.particle < s.particle_count:
                print(
                    f"drag: --particle {args.particle}: out of range, the scene has "
                    f"{s.particle_count} particles",
                    file=sys.stderr,
                )
                return 2
            before = s.positions[args.particle].tolist()
            if args.force is not None:
                d = c.drag_force(args.particle, args.force)
            else:
                d = c.drag_to(args.particle, args.to, stiffness=args.stiffness)
            c.sleep(args.seconds)  # refreshes the drag every 0.1 s (the lease is 0.5 s)
            held = c.wait_stats().active_drags
            d.release()
            after = c.wait_state(args.timeout).positions[args.particle].tolist()
            print(json.dumps({"before": before, "after": after, "active_drags": held}))
    except KeyboardInterrupt:
        # Leaving the `with` released the drag (closing a client ends its drags).
        print("drag: interrupted; the drag is released", file=sys.stderr)
        return 130
    except keel.Refused as e:
        print(f"drag: {e}", file=sys.stderr)
        return 1
    except (keel.KeelError, ValueError) as e:
        print(f"drag: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
