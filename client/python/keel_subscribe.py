"""Follow a Keel server's `state` stream from Python, without copying the particles.

    from keel_subscribe import subscribe
    for s in subscribe("keel"):
        print(s.tick, s.positions[0], s.velocities[0])

Each yielded `State` holds numpy arrays `positions` and `velocities` of shape (n, 3) that are
views straight into the iceoryx2 shared-memory sample: no copy is made. The sample is handed
back to iceoryx2 when the generator moves on, so the arrays are valid only until the next
iteration; call `.copy()` on them (or `State.copy()`) to keep them.

Needs the iceoryx2 PyPI package 0.10.x, numpy and the `keel` package beside it (or installed:
`pip install -e client/python`), whose ctypes structs mirror keel-proto's `#[repr(C)]` types;
for every service, see `keel.Client`.

Run as a script it prints JSON lines like `keel watch`:

    python keel_subscribe.py --namespace keel --count 3
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import signal
import sys
import time
from dataclasses import dataclass
from typing import Any, Iterator, Optional

import iceoryx2 as iox2
import numpy as np


# The structs are the package's (keel/wire.py, checked against docs/protocol.md); this module
# is the package's plain generator over the state, kept for scripts that use it.
from keel.shm import Segments, key_of  # noqa: E402
from keel.wire import Particle, StateHeader, check_namespace, file_prefix, slice_bytes  # noqa: E402

# The settings of keel-proto's `state` builder (proto/src/services.rs): an opener must ask for
# exactly what the server created the service with.
MAX_SUBSCRIBERS = 20  # keel_proto::services: 16 watchers + 4 viewers
MAX_NODES = 64


@dataclass
class State:
    tick: int
    steps: int
    sim_time: float
    generation: int
    paused: bool
    positions: np.ndarray
    velocities: np.ndarray
    substeps: int = 1
    error_estimate: float = 0.0
    budget_limited: bool = False
    # Keeps the shared-memory sample alive (and so the arrays valid) while this is held.
    _sample: Any = None

    def copy(self) -> "State":
        return State(
            self.tick,
            self.steps,
            self.sim_time,
            self.generation,
            self.paused,
            self.positions.copy(),
            self.velocities.copy(),
            self.substeps,
            self.error_estimate,
            self.budget_limited,
        )


class NoServer(RuntimeError):
    pass


def _config(namespace: str) -> Any:
    # keel-proto's Namespace::config: each namespace has its own file prefix, so a server in
    # another namespace (or $KEEL_DOMAIN) is invisible.
    cfg = iox2.config.default()
    domain = os.environ.get("KEEL_DOMAIN", "")
    prefix = f"keel-{domain}.{namespace}." if domain else f"keel.{namespace}."
    cfg.global_cfg.prefix = iox2.FileName.new(prefix)
    return cfg


def _keep_termination_requests(node: Any) -> None:
    """keel-proto's keep_termination_requests: iceoryx2 records only the last signal it
    caught, SIGCONT too, and `timeout` and systemd send SIGCONT right after SIGTERM, which
    erased it. One look through the node installs iceoryx2's handlers; then SIGCONT and SIGURG
    get their default actions back. A SIGINT or SIGTERM that already came is a
    KeyboardInterrupt."""
    try:
        node.wait(iox2.Duration.from_secs(0))
        asked = False
    except iox2.NodeWaitFailure as e:
        asked = "TerminationRequest" in repr(e)
    try:
        signal.signal(signal.SIGCONT, signal.SIG_DFL)
        signal.signal(signal.SIGURG, signal.SIG_DFL)
    except (ValueError, OSError):
        pass  # not the main thread
    if asked:
        raise KeyboardInterrupt("SIGINT or SIGTERM")


def _drop_node_counter(namespace: str) -> None:
    """Removes iceoryx2's node counter of the namespace when no node of it is left (keel-proto's
    remove_node_counter)."""
    try:
        if iox2.Node.list(iox2.ServiceType.Ipc, _config(namespace)):
            return
    except Exception:
        return
    for f in glob.glob(f"/dev/shm/{file_prefix(namespace)}*.global_mgmt"):
        try:
            os.remove(f)
        except OSError:
            pass


def _open_state(node: Any, namespace: str) -> Any:
    return (
        node.service_builder(iox2.ServiceName.new(f"{namespace}/state"))
        .publish_subscribe(iox2.Slice[Particle])
        .user_header(StateHeader)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(True)
        .max_publishers(2)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .open()
    )


def _view(sample: Any, segments: Segments) -> State:
    h = sample.user_header().contents
    # The count comes from the header; the slice's length is checked against it, in elements
    # or in bytes (iceoryx2's Python package 0.10 reports bytes: its issue #1533), so a bad
    # header cannot read past the sample (a WireError).
    n = int(h.particle_count)
    slice_bytes(n, int(sample.payload().len()), Particle, "state sample")
    if n == 0:
        empty = np.zeros((0, 3))
        pos = vel = empty
    else:
        # A view over the shared memory, (n, 2, 3): [:, 0] positions, [:, 1] velocities, of
        # the package's own mapping of it (keel/shm.py: a view kept past a load that moved
        # the publisher's segment must not read memory iceoryx2 unmapped).
        key = key_of(sample, int(h.generation), n)
        arr = segments.doubles(sample.payload_ptr, 6 * n, key).reshape(n, 2, 3)
        pos, vel = arr[:, 0, :], arr[:, 1, :]
        # Read-only: the memory is the publisher's.
        pos.flags.writeable = False
        vel.flags.writeable = False
    return State(
        int(h.tick),
        int(h.steps),
        float(h.sim_time),
        int(h.generation),
        bool(h.paused),
        pos,
        vel,
        int(h.substeps),
        float(h.error_estimate),
        bool(h.budget_limited),
        sample,
    )


def subscribe(
    namespace: str = "keel",
    connect_timeout: float = 5.0,
    idle_timeout: Optional[float] = None,
    poll_interval: float = 0.001,
    stale_after: Optional[float] = 1.0,
) -> Iterator[State]:
    """Yields every state the server publishes.

    A joiner first gets the service's history sample: the latest state. It is skipped when
    older than `stale_after` seconds (None keeps it) unless it says paused: a running server
    publishes every tick, so an old sample of a running server is one a dead server left.

    Waits up to `connect_timeout` seconds for the service; raises NoServer when it never
    appears. Ends (returns) when no state came for `idle_timeout` seconds, if given.
    """
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().config(_config(namespace)).create(iox2.ServiceType.Ipc)
    start = time.monotonic()
    try:
        _keep_termination_requests(node)
        while True:
            why = None
            try:
                service = _open_state(node, namespace)
                break
            except Exception as e:  # the service does not exist (yet)
                why = str(e)
            if time.monotonic() - start > connect_timeout:
                # Raised out of the except clause: its exception's traceback would hold the
                # node past this frame.
                raise NoServer(
                    f"no keel server in namespace `{namespace}` after {connect_timeout} s: {why}"
                )
            time.sleep(0.05)
    except BaseException:
        # The node goes now, and with the namespace's last node its node counter, as the
        # package's Client does: left to the interpreter's exit, it left a file of the
        # namespace in /dev/shm (found from outside).
        del node
        _drop_node_counter(namespace)
        raise
    subscriber = service.subscriber_builder().create()
    segments = Segments()
    last = time.monotonic()
    try:
        while True:
            sample = subscriber.receive()
            if sample is None:
                if idle_timeout is not None and time.monotonic() - last > idle_timeout:
                    return
                time.sleep(poll_interval)
                # iceoryx2 catches SIGINT and SIGTERM (Python never sees them); its node
                # reports them once: Ctrl-C ends the generator as KeyboardInterrupt.
                try:
                    node.wait(iox2.Duration.from_secs(0))
                except iox2.NodeWaitFailure as e:
                    if "TerminationRequest" in repr(e):
                        raise KeyboardInterrupt("SIGINT or SIGTERM") from None
                continue
            last = time.monotonic()
            if stale_after is not None:
                h = sample.user_header().contents
                age = time.time_ns() - h.sent_unix_ns
                stale_after_first, stale_after = stale_after, None
                # A paused server's state is current however old: it is republished, saying
                # paused, when the pause begins, and not again until something changes.
                if not h.paused and age > stale_after_first * 1e9:
                    sample.delete()
                    continue
            try:
                yield _view(sample, segments)
            finally:
                # Hand the sample back before the next receive: at most two may be borrowed.
                sample.delete()
    finally:
        # Explicitly, not at interpreter exit (which may skip it): a port left behind by an
        # unclean exit is taken over, stale sample included, by the next subscriber.
        subscriber.delete()
        node.delete() if hasattr(node, "delete") else None


def _at_least_one(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text}: must be an integer >= 1")
    return n


def _positive_seconds(text: str) -> float:
    t = float(text)
    if not (t > 0 and t < float("inf")):
        raise argparse.ArgumentTypeError(f"{text}: must be a finite number of seconds > 0")
    return t


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--namespace", default="keel")
    ap.add_argument("--count", type=_at_least_one, default=None, help="stop after N states")
    ap.add_argument(
        "--timeout",
        type=_positive_seconds,
        default=5.0,
        help="seconds to wait for the server, and for each next state before giving up",
    )
    args = ap.parse_args(argv)
    try:
        check_namespace(args.namespace)
    except ValueError as e:
        print(f"keel_subscribe: {e}", file=sys.stderr)
        return 2
    printed = 0
    paused = False
    states = subscribe(args.namespace, args.timeout, idle_timeout=args.timeout)
    try:
        for s in states:
            line = {
                "tick": s.tick,
                "step": s.steps,
                "t": s.sim_time,
                "generation": s.generation,
                "paused": s.paused,
                "substeps": s.substeps,
                "error_estimate": s.error_estimate,
                "budget_limited": s.budget_limited,
                "positions": s.positions.tolist(),
                "velocities": s.velocities.tolist(),
            }
            print(json.dumps(line), flush=True)
            printed += 1
            paused = s.paused
            if args.count is not None and printed >= args.count:
                return 0
    except NoServer as e:
        print(f"keel_subscribe: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    finally:
        states.close()
    # The stream went quiet for --timeout seconds before --count (or Ctrl-C): not an end
    # to report as success. A running server publishes every tick, so it went away; a
    # paused one publishes only when something changes.
    why = (
        "the server is paused (it publishes again when something changes)"
        if paused
        else "the server went away"
    )
    print(
        f"keel_subscribe: no state for {args.timeout} s after {printed}: {why}",
        file=sys.stderr,
    )
    return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
