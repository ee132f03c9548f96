"""Keel's Python client: every service of a Keel server (docs/protocol.md) over iceoryx2.

    import keel
    with keel.Client("keel") as c:
        s = c.wait_state()          # zero-copy numpy views: s.positions, s.velocities
        c.pause(); c.step(1); c.resume()
        d = c.drag_to(1000, (0.0, 1.0, 0.0)); c.sleep(1.0); d.release()

See client.py for the API and docs/client.md for the examples.
"""

from .client import (
    Client,
    Drag,
    Full,
    KeelError,
    NoServer,
    Refused,
    Scene,
    ServerGone,
    State,
    Status,
    Timeout,
    config,
)
from .wire import WireError

__all__ = [
    "Client",
    "Drag",
    "Full",
    "KeelError",
    "NoServer",
    "Refused",
    "Scene",
    "ServerGone",
    "State",
    "Status",
    "Timeout",
    "WireError",
    "config",
]
