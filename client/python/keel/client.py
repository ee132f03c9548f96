"""A client of one Keel server: every service of docs/protocol.md from Python.

    import keel
    with keel.Client("keel") as c:
        c.pause()
        c.step(10)
        s = c.wait_state()              # zero-copy numpy views of the shared memory
        print(s.steps, s.positions[0])
        d = c.drag_force(0, (0.0, 2.0, 0.0))
        c.sleep(1.0)                    # waits, keeping the drag's lease alive
        d.release()

Ctrl-C (SIGINT) and SIGTERM, which iceoryx2 catches, end a wait with KeyboardInterrupt;
`close()` (or leaving a `with` block) then releases the held drags.

One thread: iceoryx2's ports are not to be shared between threads, so nothing runs in the
background. Held drags are refreshed (every 0.1 s, well inside the server's lease) from
inside every wait of this client and `sleep`; a script that blocks elsewhere for longer than
the lease (0.5 s) should call `refresh()` or `sleep()` in its loop.

Waits block on the server's `updates` events (no polling): each wakes on the event, takes the
newest sample, and checks every 0.25 s that the server's node still lives (ServerGone).
"""

from __future__ import annotations

import ctypes
import glob
import math
import numbers
import os
import signal
import time
from typing import Any, Callable, Optional, Sequence

import iceoryx2 as iox2
import numpy as np

from . import shm, wire
from .wire import (
    ControlRequest,
    ControlResponse,
    DragCommand,
    Particle,
    SceneHeader,
    SceneItem,
    StateHeader,
    Stats,
    WireError,
)

_SLICE = 0.1  # longest single block of a wait: drags are refreshed at least this often
_ALIVE_CHECK = 0.25


# A request's timeout when no server port took it (none exists, or not yet).
_NOBODY_TOOK = "no server took the control request"


class KeelError(RuntimeError):
    pass


class NoServer(KeelError):
    """No server answered in the namespace."""


class ServerGone(KeelError):
    """The server was there and went away."""


class Refused(KeelError):
    """The server refused the request; the message says why."""


class Timeout(KeelError, TimeoutError):
    """Nothing came within the timeout (the server is alive)."""


class Full(KeelError):
    """The server turned this client away: every slot of one of its limits is taken
    (docs/protocol.md, Limits); the message names the limit and its size."""


def _full(what: str, limit: int, sizing: str) -> Full:
    return Full(
        f"the server is full: all {limit} {what} are taken ({sizing}; see docs/protocol.md, "
        f"Limits); try again when a client has ended"
    )


def _exceeds(e: BaseException) -> bool:
    """Whether an iceoryx2 error is a limit's (ExceedsMaxSupported..., ExceedsMaxNumberOf...)."""
    return "ExceedsMax" in f"{e!r} {e}"


def config(namespace: str) -> Any:
    """keel-proto's Namespace::config: the file prefix `keel.NS.` (`keel-DOMAIN.NS.` with
    $KEEL_DOMAIN set) isolates the namespace."""
    cfg = iox2.config.default()
    cfg.global_cfg.prefix = iox2.FileName.new(wire.file_prefix(namespace))
    return cfg


def _svc(node: Any, ns: str, what: str) -> Any:
    return node.service_builder(iox2.ServiceName.new(f"{ns}/{what}"))


def _open_all(node: Any, ns: str) -> dict:
    """Opens every service with keel-proto's settings (an opener need not repeat them; it
    does, so a server of another version fails here with the reason)."""
    n, subs = wire.MAX_NODES, wire.MAX_SUBSCRIBERS
    return {
        "state": _svc(node, ns, "state")
        .publish_subscribe(iox2.Slice[Particle])
        .user_header(StateHeader)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(True)
        .max_publishers(2)
        .max_subscribers(subs)
        .max_nodes(n)
        .open(),
        "scene": _svc(node, ns, "scene")
        .publish_subscribe(iox2.Slice[SceneItem])
        .user_header(SceneHeader)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(1)
        .enable_safe_overflow(True)
        .max_publishers(2)
        .max_subscribers(subs)
        .max_nodes(n)
        .open(),
        "stats": _svc(node, ns, "stats")
        .publish_subscribe(Stats)
        .history_size(1)
        .subscriber_max_buffer_size(4)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(True)
        .max_publishers(2)
        .max_subscribers(wire.MAX_STATS_SUBSCRIBERS)
        .max_nodes(n)
        .open(),
        "drag": _svc(node, ns, "drag")
        .publish_subscribe(DragCommand)
        .history_size(0)
        .subscriber_max_buffer_size(wire.DRAG_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(True)
        .max_publishers(wire.MAX_DRAG_CLIENTS)
        .max_subscribers(2)
        .max_nodes(n)
        .open(),
        "control": _svc(node, ns, "control")
        .request_response(ControlRequest, ControlResponse)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .max_servers(2)
        .max_clients(wire.MAX_CONTROL_CLIENTS)
        .max_nodes(n)
        .open(),
        "updates": _svc(node, ns, "updates")
        .event()
        .max_notifiers(2)
        .max_listeners(n)
        .max_nodes(n)
        .event_id_max_value(8)
        .open(),
        "control-request": _svc(node, ns, "control-request")
        .event()
        .max_notifiers(n)
        .max_listeners(2)
        .max_nodes(n)
        .event_id_max_value(8)
        .open(),
        "control-reply": _svc(node, ns, "control-reply")
        .event()
        .max_notifiers(2)
        .max_listeners(n)
        .max_nodes(n)
        .event_id_max_value(8)
        .open(),
    }


def _node_id(node_id: Any) -> Optional[int]:
    """The integer of an iceoryx2 UniqueNodeId (an inaccessible or undefined node's state
    carries the id itself), or None when it cannot be read."""
    try:
        return int(_value(node_id).value)
    except Exception:
        return None


def _value(x: Any) -> Any:
    """A property in some versions of the binding is a method in others."""
    return x() if callable(x) else x


class Status:
    """The server's state as a control answer reports it."""

    def __init__(self, r: ControlResponse):
        self.ok = bool(r.ok)
        self.paused = bool(r.paused)
        self.tick = int(r.tick)
        self.steps = int(r.steps)
        self.generation = int(r.generation)
        self.particle_count = int(r.particle_count)
        self.rate_hz = float(r.rate_hz)
        self.server_node = (int(r.server_node[0]) << 64) | int(r.server_node[1])
        self.message = wire.text_of(r.message, r.message_len)

    def __repr__(self) -> str:
        return (
            f"Status(message={self.message!r}, tick={self.tick}, steps={self.steps}, "
            f"generation={self.generation}, particles={self.particle_count}, "
            f"rate_hz={self.rate_hz}, paused={self.paused})"
        )


class _Mapping:
    """What a state subscriber's views are of: the package's own mappings of its shared
    memory (keel/shm.py), so a view never depends on iceoryx2's mapping, which goes with the
    subscriber (reading a view after `close()` read unmapped memory: a segfault) or with a
    segment the publisher left."""

    def __init__(self) -> None:
        self.segments = shm.Segments()


def _remove_node_counter(namespace: str) -> None:
    for f in glob.glob(f"/dev/shm/{wire.file_prefix(namespace)}*.global_mgmt"):
        try:
            os.remove(f)
        except OSError:
            pass


class State:
    """One published state. `positions` and `velocities` are (n, 3) read-only numpy views of
    the shared-memory sample, no copy: valid until this client receives the next state (or
    `release()`); `copy()` keeps them. After that they show whatever the server wrote there
    since: the views are of the package's own mapping of that memory (keel/shm.py), which
    stays while a view lives, past `close()` and a load that moved the publisher to a
    bigger segment."""

    def __init__(self, sample: Any, mapping: Optional[_Mapping] = None):
        h = sample.user_header().contents
        self.tick = int(h.tick)
        self.steps = int(h.steps)
        self.sim_time = float(h.sim_time)
        self.generation = int(h.generation)
        self.particle_count = int(h.particle_count)
        self.sent_unix_ns = int(h.sent_unix_ns)
        self.paused = bool(h.paused)
        self.substeps = int(h.substeps)
        self.error_estimate = float(h.error_estimate)
        self.budget_limited = bool(h.budget_limited)
        n = self.particle_count
        wire.slice_bytes(n, int(sample.payload().len()), Particle, "state sample")
        if n == 0:
            self.positions = self.velocities = np.zeros((0, 3))
        else:
            segments = (mapping or _Mapping()).segments
            key = shm.key_of(sample, self.generation, n)
            arr = segments.doubles(sample.payload_ptr, 6 * n, key).reshape(n, 2, 3)
            self.positions, self.velocities = arr[:, 0, :], arr[:, 1, :]
            self.positions.flags.writeable = False
            self.velocities.flags.writeable = False
        self._sample = sample

    def copy(self) -> "State":
        """A copy that outlives the sample."""
        c = object.__new__(State)
        c.__dict__.update(self.__dict__)
        c.positions = self.positions.copy()
        c.velocities = self.velocities.copy()
        c._sample = None
        return c

    def release(self) -> None:
        """Hands the sample back to iceoryx2 (the views must not be used after)."""
        if self._sample is not None:
            self._sample.delete()
            self._sample = None

    def __repr__(self) -> str:
        return (
            f"State(tick={self.tick}, steps={self.steps}, t={self.sim_time}, "
            f"generation={self.generation}, particles={self.particle_count}, "
            f"paused={self.paused})"
        )


SCENE_ITEM_DTYPE = np.dtype(
    [
        ("kind", "<u4"),
        ("a", "<u4"),
        ("b", "<u4"),
        ("_reserved", "<u4"),
        ("direction", "<f8", (3,)),
        ("point", "<f8", (3,)),
        ("value", "<f8"),
    ]
)
assert SCENE_ITEM_DTYPE.itemsize == ctypes.sizeof(SceneItem)


class Scene:
    """A copy of the published topology: the header's fields and the items as a numpy
    structured array (fields of keel::SceneItem)."""

    def __init__(self, sample: Any):
        h = SceneHeader.from_buffer_copy(sample.user_header().contents)
        self.header = h
        self.generation = int(h.generation)
        self.particle_count = int(h.particle_count)
        self.tick_seconds = float(h.tick_seconds)
        self.name = wire.text_of(h.name, h.name_len)
        self.drag_stiffness = float(h.drag_stiffness)
        self.drag_max_force = float(h.drag_max_force)
        count = int(h.edge_count + h.constraint_count + h.effect_count)
        nbytes = wire.slice_bytes(count, int(sample.payload().len()), SceneItem, "scene sample")
        raw = ctypes.string_at(sample.payload_ptr, nbytes)
        self.items = np.frombuffer(raw, dtype=SCENE_ITEM_DTYPE).copy()

    def of_kind(self, kind: int) -> np.ndarray:
        return self.items[self.items["kind"] == kind]

    def edges(self) -> np.ndarray:
        """(m, 2) particle index pairs of the springs."""
        e = self.of_kind(wire.ITEM_EDGE)
        return np.stack([e["a"], e["b"]], axis=1) if len(e) else np.zeros((0, 2), np.uint32)

    def pinned(self) -> np.ndarray:
        return self.of_kind(wire.ITEM_PIN)["a"]

    def __repr__(self) -> str:
        return (
            f"Scene({self.name!r}, generation={self.generation}, "
            f"particles={self.particle_count}, items={len(self.items)})"
        )


class Drag:
    """A drag this client holds: the last command sent, resent by the client's waits until
    `release()` (a Drag dropped unreleased is still held: the client keeps it). As a context
    manager, `with c.drag_force(...) as d:` releases it at the block's end, an exception's
    too."""

    def __enter__(self) -> "Drag":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __init__(self, client: "Client", cmd: DragCommand):
        self._client = client
        self.cmd = cmd
        self.last_sent = 0.0
        self.active = True
        self.confirming = False  # not refreshed while its start is being confirmed

    @property
    def particle(self) -> int:
        return int(self.cmd.particle)

    @property
    def handle(self) -> int:
        return int(self.cmd.handle)

    def _check_active(self) -> None:
        if not self.active:
            raise KeelError(f"drag {self.handle} was released (start a new one)")

    def update(self, vector: Sequence[float]) -> None:
        """The new force (N) or target (m)."""
        self._check_active()
        self.cmd.action = wire.ACTION_UPDATE
        self.cmd.vector[:] = _vec3(vector)
        self._client._send_drag(self)

    def refresh(self) -> None:
        self._check_active()
        self.cmd.action = wire.ACTION_UPDATE
        self._client._send_drag(self)

    def release(self) -> None:
        if self.active:
            self.cmd.action = wire.ACTION_END
            self._client._send_drag(self)
            self.active = False
            self._client._drags.remove(self)


def _integer(what: str, x: Any, least: int) -> int:
    """x as an int (numpy's integers too; not a bool), at least `least`; ValueError naming
    `what` otherwise."""
    if isinstance(x, bool) or not isinstance(x, numbers.Integral) or int(x) < least:
        raise ValueError(f"{what}, got {x!r}")
    return int(x)


def _terminate(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt("SIGTERM")


# The most ticks one `step` request may ask for (the server's MAX_STEP, commands.rs).
MAX_STEP = 10_000_000

def _python_signals() -> None:
    """Gives SIGINT and SIGTERM back to Python after iceoryx2 took them (it installs its own
    handlers when a node is created and when it creates shared memory), so that a script's
    Ctrl-C or SIGTERM ends it anywhere, not only inside this package's waits: a script in its
    own `time.sleep` loop with a client open ignored both (found from outside). SIGINT gets
    Python's own handler again (KeyboardInterrupt); SIGTERM, left at its default by the
    script, raises KeyboardInterrupt too, so a `with keel.Client(...)` block releases its
    drags. A handler the script set itself is kept. Only the main thread can set them."""
    try:
        signal.signal(signal.SIGINT, signal.getsignal(signal.SIGINT) or signal.default_int_handler)
        term = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, _terminate if term in (signal.SIG_DFL, None) else term)
    except (ValueError, TypeError, OSError):
        pass  # not the main thread, or a handler Python cannot re-install


def _seconds(what: str, x: Any) -> float:
    """A duration in seconds: a number >= 0, not NaN (a NaN timeout never ran out, and a
    string one failed inside with a TypeError; found from outside)."""
    if isinstance(x, bool) or not isinstance(x, numbers.Real) or not float(x) >= 0.0:
        raise ValueError(f"{what} must be a number of seconds >= 0, got {x!r}")
    return float(x)


def _vec3(v: Sequence[float]) -> list:
    """Three finite numbers (a string is not a vector: "123" was taken as (1, 2, 3); a NaN
    update ended the drag at the server while it stayed active here; found from outside)."""
    if isinstance(v, (str, bytes)):
        raise TypeError(f"a 3-vector is 3 numbers, got the string {v!r}")
    vals = [float(x) for x in v]
    if len(vals) != 3:
        raise ValueError(f"a 3-vector is 3 numbers, got {len(vals)}")
    if not all(math.isfinite(x) for x in vals):
        raise ValueError(f"a 3-vector is 3 finite numbers, got {vals}")
    return vals


class Client:
    """The connection to the server of one namespace (see the module's doc)."""

    def __init__(self, namespace: str = "keel", timeout: float = 5.0):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.namespace = wire.check_namespace(namespace)
        timeout = _seconds("timeout", timeout)
        self._cfg = config(namespace)
        self._node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new("keel-client"))
            .config(self._cfg)
            .create(iox2.ServiceType.Ipc)
        )
        _python_signals()
        self._closed = False
        self._drags: list = []
        self._state_sub = self._scene_sub = self._stats_sub = self._drag_pub = None
        self._mapping: Optional[_Mapping] = None
        self._current: Optional[State] = None
        self._scene: Optional[Scene] = None
        self._seq = 0
        self._next_handle = 0
        self._server_node = 0
        self._last_alive = time.monotonic()
        self._missed_alive = False
        start = time.monotonic()
        while True:
            try:
                self._svc = _open_all(self._node, namespace)
                _python_signals()
                break
            except Exception as e:  # a service does not exist (yet)
                if "ExceedsMaxNumberOfNodes" in f"{e!r} {e}":
                    self._drop_node()
                    raise _full(
                        "process slots (iceoryx2 nodes)", wire.MAX_NODES,
                        "2 servers + the control clients",
                    ) from None
                if time.monotonic() - start >= timeout:
                    self._drop_node()
                    raise NoServer(
                        f"no keel server in namespace `{namespace}` (waited {timeout} s; {e}); "
                        f"start one with `keel-server run --namespace {namespace}`"
                    ) from None
                # Ctrl-C while waiting for a server: iceoryx2's catch or Python's own.
                try:
                    self._check_signals()
                    time.sleep(0.02)
                except KeyboardInterrupt:
                    self._drop_node()
                    raise
        try:
            self._control = self._svc["control"].client_builder().create()
        except Exception as e:
            if not _exceeds(e):
                raise
            self.close()
            raise _full(
                "control clients", wire.MAX_CONTROL_CLIENTS, "every client holds one"
            ) from None
        self._request_notifier = self._svc["control-request"].notifier_builder().create()
        self._reply_listener = self._svc["control-reply"].listener_builder().create()
        self._updates = self._svc["updates"].listener_builder().create()
        # Services can outlive a crashed server: only an answer proves one is there.
        # A ping a server took but did not answer is sent again every second: the port that
        # took it may be a server's that is shutting down while the next one starts.
        left = max(0.5, timeout - (time.monotonic() - start))
        deadline = time.monotonic() + left
        taken = False
        try:
            while True:
                try:
                    self.ping(timeout=max(0.0, min(1.0, deadline - time.monotonic())))
                    break
                except Timeout as e:
                    taken = str(e) != _NOBODY_TOOK  # the last try says
                if time.monotonic() >= deadline:
                    if taken:
                        # A server's port took the ping: it lives, but its loop is busy.
                        raise Timeout(
                            f"the keel server of namespace `{namespace}` took the ping but did "
                            f"not answer within {left:.1f} s: it is busy (a long step or load)"
                        )
                    raise NoServer(
                        f"no keel server in namespace `{namespace}`: its services exist but "
                        "nobody answers"
                    )
        except BaseException:
            self.close()
            raise

    # ---- lifetime ---------------------------------------------------------------------------

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def node_id(self) -> int:
        """This client's iceoryx2 node id: what its drags carry as `client_node`."""
        self._check_open()
        return int(_value(self._node.id).value)

    def close(self) -> None:
        """Releases the held drags, then hands every port, service and the node back."""
        if self._closed:
            return
        for d in list(self._drags):
            try:
                d.release()
            except Exception:
                pass
        self._closed = True
        if self._current is not None:
            self._current.release()
            self._current = None
        # Views of states still alive are of the package's own mappings (keel/shm.py):
        # the subscriber and the node can go now.
        self._mapping = None
        for port in (
            "_state_sub",
            "_scene_sub",
            "_stats_sub",
            "_drag_pub",
            "_control",
            "_request_notifier",
            "_reply_listener",
            "_updates",
        ):
            p = getattr(self, port, None)
            if p is not None:
                p.delete()
                setattr(self, port, None)
        self._svc = {}
        self._drop_node()

    def _drop_node(self) -> None:
        # The last one out removes iceoryx2's node counter (as keel-proto's
        # remove_node_counter): a short-lived namespace leaves nothing behind.
        node, self._node = self._node, None
        if node is None:
            return
        try:
            others = len(iox2.Node.list(iox2.ServiceType.Ipc, self._cfg)) - 1
        except Exception:
            others = 1
        if hasattr(node, "delete"):
            node.delete()
        del node
        if others <= 0:
            _remove_node_counter(self.namespace)

    # ---- waiting ----------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise KeelError("this client is closed")

    def _subscriber(self, what: str, limit: int) -> Any:
        """A subscriber of the service `what`, or Full naming its limit."""
        sizing = {
            "state": "16 watchers + 4 viewers",
            "scene": "16 watchers + 4 viewers",
            "stats": "16 watchers + 4 viewers + 4 drag starts",
        }[what]
        try:
            return self._svc[what].subscriber_builder().create()
        except Exception as e:
            if _exceeds(e):
                raise _full(f"`{what}` subscribers", limit, sizing) from None
            raise

    def _keepalive(self) -> None:
        now = time.monotonic()
        for d in list(self._drags):
            if now - d.last_sent >= wire.DRAG_REFRESH_S and not d.confirming:
                d.refresh()

    def _server_gone(self, message: str) -> ServerGone:
        """The ServerGone to raise; the drags this client held end with the server: none is
        refreshed again (a client whose waits went on after a server's restart resent its
        old drag to the new server; found from outside), and each says it was released."""
        for d in self._drags:
            d.active = False
        self._drags.clear()
        return ServerGone(message)

    def check_alive(self) -> None:
        """Raises ServerGone when the server's node no longer lives: not listed alive at two
        checks in a row (looked up at most every 0.25 s). A node whose state iceoryx2 cannot
        tell (inaccessible, undefined) counts as alive, as in the Rust client."""
        now = time.monotonic()
        if not self._server_node or now - self._last_alive < _ALIVE_CHECK:
            return
        self._last_alive = now
        try:
            nodes = iox2.Node.list(iox2.ServiceType.Ipc, self._cfg)
        except Exception:
            return
        for st in nodes:
            if isinstance(st, iox2.NodeState.Alive):
                if int(_value(st[0].id).value) == self._server_node:
                    self._missed_alive = False
                    return
            elif not isinstance(st, iox2.NodeState.Dead) and _node_id(st[0]) == self._server_node:
                # Inaccessible or undefined: not known to be gone.
                self._missed_alive = False
                return
        if not self._missed_alive:
            self._missed_alive = True
            return
        raise self._server_gone(f"the keel server of namespace `{self.namespace}` went away")

    def _block(self, listener: Any, seconds: float) -> bool:
        """Blocks on a listener up to `seconds` (at most 0.1 s, for the drags); True when the
        server said goodbye. Raises KeyboardInterrupt on SIGINT or SIGTERM."""
        try:
            if seconds > 0.0:
                evs = listener.timed_wait(iox2.Duration.from_secs_f64(min(seconds, _SLICE)))
            else:
                # iceoryx2's timed_wait of 0 s blocks until an event comes (a socket's
                # receive timeout of 0 is none): a request sent while no server's port was
                # there waited for good on a namespace whose server had gone.
                evs = listener.try_wait()
        except iox2.ListenerWaitError:
            evs = []  # a signal cut the wait short: see below whether it was a termination
        self._check_signals()
        return listener is self._updates and any(
            e.id.as_value == wire.UPDATE_BYE for e in evs
        )

    def _check_signals(self) -> None:
        """iceoryx2 catches SIGINT and SIGTERM (Python never sees them): its node reports
        them once, and this turns them into KeyboardInterrupt, so a script's Ctrl-C ends its
        waits, and `with keel.Client(...)` then releases its drags."""
        try:
            self._node.wait(iox2.Duration.from_secs(0))
        except iox2.NodeWaitFailure as e:
            if "TerminationRequest" in repr(e):
                raise KeyboardInterrupt("SIGINT or SIGTERM") from None

    def _wait(self, poll: Callable[[], Any], timeout: float, what: str) -> Any:
        self._check_open()
        deadline = time.monotonic() + _seconds("timeout", timeout)
        while True:
            v = poll()
            if v is not None:
                return v
            self._keepalive()
            left = deadline - time.monotonic()
            if left <= 0:
                raise Timeout(f"no {what} within {timeout} s")
            if self._block(self._updates, left):
                raise self._server_gone(f"the keel server of namespace `{self.namespace}` shut down")
            self.check_alive()

    def sleep(self, seconds: float) -> None:
        """Waits, keeping the held drags alive and watching the server."""
        self._check_open()
        deadline = time.monotonic() + _seconds("seconds", seconds)
        while True:
            self._keepalive()
            left = deadline - time.monotonic()
            if left <= 0:
                return
            if self._block(self._updates, left):
                raise self._server_gone(f"the keel server of namespace `{self.namespace}` shut down")
            self.check_alive()

    # ---- control ----------------------------------------------------------------------------

    def request(
        self,
        op: int,
        text: Optional[str] = None,
        count: int = 0,
        value: float = 0.0,
        timeout: float = 5.0,
    ) -> Status:
        """Sends one control request and waits for its answer; Refused when not ok."""
        timeout = _seconds("timeout", timeout)
        req = ControlRequest()
        req.op = op
        # The wire's count is a u64: ctypes would wrap a larger or negative one silently
        # (step(2**64 + 3) stepped 3 ticks; found from outside).
        if isinstance(count, bool) or not isinstance(count, numbers.Integral) or not (
            0 <= int(count) < 2**64
        ):
            raise ValueError(f"count must be an integer from 0 to 2^64 - 1, got {count!r}")
        if text is not None and not isinstance(text, str):
            raise TypeError(f"text must be a str, got {type(text).__name__}")
        req.count = count
        req.value = value
        if text is not None:
            b = text.encode("utf-8")
            if len(b) > wire.CONTROL_TEXT_MAX:
                raise ValueError(
                    f"{len(b)} bytes do not fit a control request "
                    f"({wire.CONTROL_TEXT_MAX} bytes at most)"
                )
            ctypes.memmove(req.text, b, len(b))
            req.text_len = len(b)
        self._check_open()
        start = time.monotonic()
        pending = self._send_request(req)
        try:
            while True:
                if _value(pending.number_of_server_connections) == 0:
                    # Sent before the server's port existed: nobody will answer this one.
                    time.sleep(0.01)
                    # A server that said goodbye or died takes nothing: say so, not Timeout.
                    if self._block(self._updates, 0.0):
                        raise self._server_gone(
                            f"the keel server of namespace `{self.namespace}` shut down"
                        )
                    self.check_alive()
                    if time.monotonic() - start >= timeout:
                        raise Timeout(_NOBODY_TOOK)
                    pending.delete()
                    pending = self._send_request(req)
                    continue
                resp = pending.receive()
                if resp is not None:
                    r = ControlResponse.from_buffer_copy(resp.payload().contents)
                    resp.delete()
                    st = Status(r)
                    self._server_node = st.server_node
                    if not st.ok:
                        raise Refused(st.message)
                    return st
                self._keepalive()
                left = timeout - (time.monotonic() - start)
                if left <= 0:
                    raise Timeout(
                        f"the server took the control request but did not answer within "
                        f"{timeout} s (it is busy: a long step or load)"
                    )
                self._block(self._reply_listener, left)
                self.check_alive()
        finally:
            pending.delete()

    def _send_request(self, req: ControlRequest) -> Any:
        pending = self._control.send_copy(req)
        self._request_notifier.notify()
        return pending

    def ping(self, timeout: float = 5.0) -> Status:
        return self.request(wire.OP_PING, timeout=timeout)

    status = ping

    def pause(self) -> Status:
        return self.request(wire.OP_PAUSE)

    def resume(self) -> Status:
        return self.request(wire.OP_RESUME)

    def reset(self) -> Status:
        return self.request(wire.OP_RESET)

    def shutdown(self) -> Status:
        return self.request(wire.OP_SHUTDOWN)

    def step(self, n: int = 1) -> Status:
        """Exactly `n` ticks (the server must be paused); answers when they are done."""
        n = _integer("step count must be an integer >= 1", n, 1)
        if n > MAX_STEP:
            raise ValueError(f"step count must be an integer from 1 to {MAX_STEP}, got {n}")
        rate = self.ping().rate_hz
        return self.request(wire.OP_STEP, count=n, timeout=5.0 + 2.0 * n / max(rate, 0.1))

    def set_rate(self, hz: float) -> Status:
        return self.request(wire.OP_SET_RATE, value=float(hz))

    def set(self, path_value: str, timeout: float = 60.0) -> Status:
        """A scene value by dotted path: `PATH=VALUE` (built as a load is: up to `timeout` s)."""
        return self.request(wire.OP_SET_VALUE, text=path_value, timeout=timeout)

    def load_text(self, toml: str, timeout: float = 60.0) -> Status:
        """A scene's TOML. Waits up to `timeout` s for the build (a big scene takes seconds);
        a load whose client stopped waiting is not swapped in (docs/protocol.md)."""
        return self.request(wire.OP_LOAD_TEXT, text=toml, timeout=timeout)

    def record_start(self, path: str) -> Status:
        """The server records the session to `path` (MCAP, docs/record.md), made absolute here."""
        if not isinstance(path, str) or not path.strip():
            raise ValueError(f"record_start needs a file path, got {path!r}")
        return self.request(wire.OP_RECORD_START, text=os.path.abspath(path))

    def record_stop(self) -> Status:
        """Ends the server's recording."""
        return self.request(wire.OP_RECORD_STOP)

    def load_path(self, path: str, timeout: float = 60.0) -> Status:
        """A scene file the server reads itself (made absolute here). Waits up to `timeout` s
        for the build; a load whose client stopped waiting is not swapped in."""
        return self.request(wire.OP_LOAD_PATH, text=os.path.abspath(path), timeout=timeout)

    # ---- state ------------------------------------------------------------------------------

    def _state_port(self) -> Any:
        self._check_open()
        if self._state_sub is None:
            self._state_sub = self._subscriber("state", wire.MAX_SUBSCRIBERS)
            self._mapping = _Mapping()
        return self._state_sub

    def try_state(self) -> Optional[State]:
        """The newest state not yet returned, if any (never blocks). The previous one's
        sample is handed back: its views become invalid."""
        port = self._state_port()
        # A polling loop (try_state, try_stats, refresh) must see Ctrl-C too: iceoryx2
        # catches it, so Python never would.
        self._check_signals()
        newest = port.receive()
        if newest is None:
            return None
        # A new one came: the previous one goes back first (at most 2 may be borrowed).
        if self._current is not None:
            self._current.release()
            self._current = None
        while True:
            s = port.receive()
            if s is None:
                break
            newest.delete()
            newest = s
        return self._keep(newest)

    def wait_state(self, timeout: float = 5.0) -> State:
        """The next state; while the server is paused (no new state comes) the current one,
        at once, every time."""
        self._state_port()

        def poll() -> Optional[State]:
            s = self.try_state()
            if s is None and self._current is not None and self._current.paused:
                return self._current
            return s

        return self._wait(poll, timeout, "state")

    def wait_new_state(self, timeout: float = 5.0) -> State:
        """A state this client has not had yet, paused or not (the newest of those waiting)."""
        self._state_port()
        return self._wait(self.try_state, timeout, "new state")

    def try_next_state(self) -> Optional[State]:
        """The oldest state received and not yet returned, if any (never blocks): every state
        the subscriber receives, once, in the order the server sent them, where `try_state`
        takes the newest (two states sent back to back, a reset's between two ticks and the
        tick's, are both given). The previous one's sample is handed back: its views become
        invalid."""
        port = self._state_port()
        self._check_signals()
        sample = port.receive()
        if sample is None:
            return None
        if self._current is not None:
            self._current.release()
            self._current = None
        return self._keep(sample)

    def _keep(self, sample: Any) -> State:
        """The received sample as the current state (handed back when the next is taken); a
        sample that is not a state is handed back at once."""
        try:
            st = State(sample, self._mapping)
        except WireError:
            sample.delete()
            raise
        self._current = st
        return st

    def wait_next_state(self, timeout: float = 5.0) -> State:
        """The next state in the order the server sent them (see `try_next_state`): what
        `keel watch` prints."""
        self._state_port()
        return self._wait(self.try_next_state, timeout, "next state")

    def wait_state_where(self, pred: Callable[[State], bool], timeout: float = 5.0) -> State:
        """The next state for which `pred` holds (the current one while paused, if it does)."""
        self._state_port()

        def poll() -> Optional[State]:
            s = self.try_state()
            if s is None and self._current is not None and self._current.paused:
                s = self._current
            return s if s is not None and pred(s) else None

        return self._wait(poll, timeout, "matching state")

    # ---- scene ------------------------------------------------------------------------------

    def _try_scene(self) -> Optional[Scene]:
        self._check_open()
        if self._scene_sub is None:
            self._scene_sub = self._subscriber("scene", wire.MAX_SUBSCRIBERS)
        fresh = None
        while True:
            s = self._scene_sub.receive()
            if s is None:
                break
            try:
                fresh = Scene(s)
            finally:
                s.delete()
        if fresh is not None:
            self._scene = fresh
        return fresh

    def scene(self, timeout: float = 5.0) -> Scene:
        """The newest topology: at once when known, else waits for it."""
        self._try_scene()
        if self._scene is not None:
            return self._scene
        return self._wait(self._try_scene, timeout, "scene")

    def wait_scene_after(self, generation: int, timeout: float = 5.0) -> Scene:
        def poll() -> Optional[Scene]:
            self._try_scene()
            s = self._scene
            return s if s is not None and s.generation > generation else None

        return self._wait(poll, timeout, "new scene")

    # ---- stats ------------------------------------------------------------------------------

    def try_stats(self) -> Optional[Stats]:
        """The newest stats since the last call (a copy), if any."""
        self._check_open()
        self._check_signals()
        if self._stats_sub is None:
            self._stats_sub = self._subscriber("stats", wire.MAX_STATS_SUBSCRIBERS)
        latest = None
        while True:
            s = self._stats_sub.receive()
            if s is None:
                break
            latest = Stats.from_buffer_copy(s.payload().contents)
            s.delete()
        return latest

    def wait_stats(self, timeout: float = 5.0) -> Stats:
        return self._wait(self.try_stats, timeout, "stats")

    def wait_stats_where(self, pred: Callable[[Stats], bool], timeout: float = 5.0) -> Stats:
        def poll() -> Optional[Stats]:
            s = self.try_stats()
            return s if s is not None and pred(s) else None

        return self._wait(poll, timeout, "matching stats")

    # ---- drags ------------------------------------------------------------------------------

    def send_drag_command(self, cmd: DragCommand) -> None:
        """Sends one command as it is (the server validates); an all-zero `client_node` gets
        this client's node id, the only one the server takes from this client."""
        self._check_open()
        if self._drag_pub is None:
            try:
                self._drag_pub = self._svc["drag"].publisher_builder().create()
                _python_signals()
            except Exception as e:
                if _exceeds(e):
                    raise _full(
                        "drag publishers", wire.MAX_DRAG_CLIENTS,
                        "32 drag clients + 4 viewers",
                    ) from None
                raise
        self._seq += 1
        cmd.seq = self._seq
        if cmd.client_node[0] == 0 and cmd.client_node[1] == 0:
            nid = self.node_id
            cmd.client_node[0] = (nid >> 64) & 0xFFFF_FFFF_FFFF_FFFF
            cmd.client_node[1] = nid & 0xFFFF_FFFF_FFFF_FFFF
        self._drag_pub.send_copy(cmd)

    def _send_drag(self, d: Drag) -> None:
        self.send_drag_command(d.cmd)
        d.last_sent = time.monotonic()

    def _start(
        self, particle: int, kind: int, vector: Sequence[float], stiffness: float, max_force: float,
        confirm: bool,
    ) -> Drag:
        particle = _integer("particle must be an index >= 0", particle, 0)
        vec = _vec3(vector)
        # The stats subscriber is taken for the confirmation only (as keel drag does): the
        # server's `stats` slots are sized for watchers, viewers and 4 starts at a time.
        had_stats = self._stats_sub is not None
        try:
            return self._start_confirmed(particle, kind, vec, stiffness, max_force, confirm)
        finally:
            if not had_stats and self._stats_sub is not None:
                self._stats_sub.delete()
                self._stats_sub = None

    def _start_confirmed(
        self, particle: int, kind: int, vec: list, stiffness: float, max_force: float,
        confirm: bool,
    ) -> Drag:
        before = None
        rtt = 0.0
        if confirm:
            asked = time.monotonic()
            n = self.ping().particle_count
            # The ping's round trip: over a slow link through bridges the look waits longer.
            rtt = time.monotonic() - asked
            if particle >= n:
                raise ValueError(f"particle {particle}: out of range, the scene has {n} particles")
            before = self.wait_stats()
        self._next_handle += 1
        cmd = DragCommand()
        cmd.handle = self._next_handle
        cmd.action = wire.ACTION_START
        cmd.kind = kind
        cmd.particle = particle
        cmd.vector[:] = vec
        cmd.stiffness = stiffness
        cmd.max_force = max_force
        d = Drag(self, cmd)
        self._send_drag(d)
        sent = time.monotonic()
        self._drags.append(d)
        if confirm:
            # Two ticks later the server has seen it: taken when it lists it among the drags
            # it holds (the refusal counts are every client's: they give the reason only).
            # Looked for from two ticks on, for up to 0.3 s (a busy server, or the bridges'
            # transit, can show it later), and not refreshed meanwhile: a refused drag's
            # refresh would be refused and counted again.
            d.confirming = True
            try:
                after = self.wait_stats_where(lambda s: s.tick >= before.tick + 2)
                started = time.monotonic()
                while (
                    not after.holds(self.drag_publisher_id, d.handle)
                    and time.monotonic() - started < 0.3
                ):
                    tick = after.tick
                    after = self.wait_stats_where(lambda s: s.tick > tick)
                # Not listed and nothing refused: taken and ended since (a lease that ran
                # out while this process was stopped) or its start lost; a refresh starts it
                # again. Refreshed and looked for up to 1 s more; never listed then, its
                # commands do not reach the server (a watch-only host's through a bridge
                # never do: such a drag was called active and did nothing).
                again = time.monotonic()
                refreshed = None
                while (
                    not after.holds(self.drag_publisher_id, d.handle)
                    and after.rejected_drags == before.rejected_drags
                    and time.monotonic() - again < max(1.0, 4.0 * rtt)
                ):
                    if refreshed is None or time.monotonic() - refreshed >= 0.1:
                        self._send_drag(d)
                        refreshed = time.monotonic()
                    tick = after.tick
                    after = self.wait_stats_where(lambda s: s.tick > tick)
            finally:
                d.confirming = False
            if not after.holds(self.drag_publisher_id, d.handle):
                d.release()
                if after.rejected_drags == before.rejected_drags:
                    raise Refused(
                        "the server does not hold the drag, and refused nothing, "
                        f"{time.monotonic() - sent:.1f} s after it was sent: its commands do "
                        "not reach the server (through keel-bridge, a watch-only host's drags "
                        "never do: docs/remote.md)"
                    )
                why = [
                    wire.REFUSALS.get(k, (None, f"reason code {k}"))[1]
                    for k in range(wire.DRAG_REFUSAL_SLOTS)
                    if after.rejected_drags_by[k] > before.rejected_drags_by[k]
                ]
                raise Refused("the drag was rejected: " + ("; ".join(why) or "no reason given"))
        return d

    @property
    def drag_publisher_id(self) -> int:
        """The unique id of this client's drag publisher (0 before its first drag command):
        with a drag's handle, what `Stats.held_drags` lists while the server holds it."""
        if self._drag_pub is None:
            return 0
        return int(_value(_value(self._drag_pub.id).value))

    def drag_force(self, particle: int, force: Sequence[float], confirm: bool = True) -> Drag:
        """A constant force (N) on a particle, kept alive by this client's waits until
        released. With `confirm`, checks the index and waits two ticks for the server to take
        it (Refused with the server's reason otherwise)."""
        return self._start(particle, wire.KIND_FORCE, force, 0.0, 0.0, confirm)

    def drag_to(
        self,
        particle: int,
        target: Sequence[float],
        stiffness: Optional[float] = None,
        max_force: Optional[float] = None,
        confirm: bool = True,
    ) -> Drag:
        """A mouse spring pulling a particle to `target` (m); stiffness per unit mass (1/s^2)
        and force limit (N), None for the server's defaults (SceneHeader's)."""
        return self._start(
            particle,
            wire.KIND_SPRING,
            target,
            0.0 if stiffness is None else float(stiffness),
            0.0 if max_force is None else float(max_force),
            confirm,
        )

    def refresh(self) -> None:
        """Resends every held drag whose last command is 0.1 s old or more."""
        self._check_open()
        self._check_signals()
        self._keepalive()
