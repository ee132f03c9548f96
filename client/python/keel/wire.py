"""Keel's wire types and service settings in ctypes: docs/protocol.md, table by table.

Every struct mirrors a `#[repr(C)]` type of keel-proto (proto/src/types.rs) field by field,
padding included; its `type_name()` is the Rust `#[type_name]`, which iceoryx2 compares when a
service is opened (a mismatch fails with IncompatibleTypes). The sizes are asserted below, and
the test `python_wire_structs_match_protocol_md` (tests/tests/python.rs) compares every offset
with docs/protocol.md's tables.
"""

from __future__ import annotations

import ctypes
import os
import re

c_u32 = ctypes.c_uint32
c_u64 = ctypes.c_uint64
c_f64 = ctypes.c_double


def _named(name: str):
    def deco(cls):
        cls.type_name = staticmethod(lambda: name)
        return cls

    return deco


@_named("keel::Particle")
class Particle(ctypes.Structure):
    _fields_ = [("position", c_f64 * 3), ("velocity", c_f64 * 3)]


@_named("keel::StateHeader")
class StateHeader(ctypes.Structure):
    _fields_ = [
        ("tick", c_u64),
        ("steps", c_u64),
        ("sim_time", c_f64),
        ("generation", c_u64),
        ("particle_count", c_u64),
        ("sent_unix_ns", c_u64),
        ("paused", c_u32),
        ("substeps", c_u32),
        ("error_estimate", c_f64),
        ("budget_limited", c_u32),
        ("_reserved", c_u32),
    ]


SCENE_NAME_MAX = 32


@_named("keel::SceneHeader")
class SceneHeader(ctypes.Structure):
    _fields_ = [
        ("generation", c_u64),
        ("particle_count", c_u64),
        ("edge_count", c_u64),
        ("constraint_count", c_u64),
        ("tick_seconds", c_f64),
        ("name_len", c_u32),
        ("_reserved", c_u32),
        ("name", ctypes.c_uint8 * SCENE_NAME_MAX),
        ("effect_count", c_u64),
        ("drag_stiffness", c_f64),
        ("drag_max_force", c_f64),
    ]


@_named("keel::SceneItem")
class SceneItem(ctypes.Structure):
    _fields_ = [
        ("kind", c_u32),
        ("a", c_u32),
        ("b", c_u32),
        ("_reserved", c_u32),
        ("direction", c_f64 * 3),
        ("point", c_f64 * 3),
        ("value", c_f64),
    ]


DRAG_REFUSAL_SLOTS = 16
HELD_DRAG_SLOTS = 64


@_named("keel::HeldDrag")
class HeldDrag(ctypes.Structure):
    """A drag the server holds: its publisher's unique id (hi, lo) and its handle."""

    _fields_ = [
        ("publisher", c_u64 * 2),
        ("handle", c_u32),
        ("_reserved", c_u32),
    ]


@_named("keel::Stats")
class Stats(ctypes.Structure):
    _fields_ = [
        ("tick", c_u64),
        ("steps", c_u64),
        ("sim_time", c_f64),
        ("generation", c_u64),
        ("particle_count", c_u64),
        ("step_seconds", c_f64),
        ("assemble_seconds", c_f64),
        ("solve_seconds", c_f64),
        ("tick_seconds", c_f64),
        ("iterations", c_u32),
        ("newton_iterations", c_u32),
        ("residual", c_f64),
        ("energy", c_f64),
        ("converged", c_u32),
        ("paused", c_u32),
        ("overruns", c_u64),
        ("real_time_factor", c_f64),
        ("rate_hz", c_f64),
        ("active_drags", c_u32),
        ("stalled", c_u32),
        ("rejected_drags", c_u64),
        ("rejected_controls", c_u64),
        ("expired_drags", c_u64),
        ("rejected_steps", c_u64),
        ("stalls", c_u64),
        ("missed_ticks", c_u64),
        ("max_tick_gap_seconds", c_f64),
        ("rejected_drags_by", c_u64 * DRAG_REFUSAL_SLOTS),
        ("error_estimate", c_f64),
        ("max_error_estimate", c_f64),
        ("substeps", c_u32),
        ("budget_limited", c_u32),
        ("budget_limited_ticks", c_u64),
        ("substep_limit", c_u32),
        ("error_rejections", c_u32),
        ("step_budget", c_f64),
        ("substep_seconds", c_f64),
        ("held_drags", HeldDrag * HELD_DRAG_SLOTS),
    ]

    def holds(self, publisher: int, handle: int) -> bool:
        """Whether the drag of this publisher id and handle is among the held ones."""
        hi, lo = (publisher >> 64) & 0xFFFF_FFFF_FFFF_FFFF, publisher & 0xFFFF_FFFF_FFFF_FFFF
        n = min(int(self.active_drags), HELD_DRAG_SLOTS)
        return any(
            d.publisher[0] == hi and d.publisher[1] == lo and d.handle == handle
            for d in self.held_drags[:n]
        )

    def rejected_by(self) -> dict:
        """The drag refusals by reason: {name: count} for each reason with any."""
        return {
            REFUSAL_NAMES.get(k, f"code_{k}"): int(n)
            for k, n in enumerate(self.rejected_drags_by)
            if n
        }

    def as_dict(self) -> dict:
        d = {}
        for name, _ in self._fields_:
            v = getattr(self, name)
            d[name] = list(v) if isinstance(v, ctypes.Array) else v
        return d


CONTROL_TEXT_MAX = 64 * 1024
CONTROL_MESSAGE_MAX = 1024


@_named("keel::ControlRequest")
class ControlRequest(ctypes.Structure):
    _fields_ = [
        ("op", c_u32),
        ("text_len", c_u32),
        ("count", c_u64),
        ("value", c_f64),
        ("text", ctypes.c_uint8 * CONTROL_TEXT_MAX),
    ]


@_named("keel::ControlResponse")
class ControlResponse(ctypes.Structure):
    _fields_ = [
        ("ok", c_u32),
        ("paused", c_u32),
        ("tick", c_u64),
        ("steps", c_u64),
        ("generation", c_u64),
        ("particle_count", c_u64),
        ("rate_hz", c_f64),
        ("server_node", c_u64 * 2),
        ("message_len", c_u32),
        ("_reserved", c_u32),
        ("message", ctypes.c_uint8 * CONTROL_MESSAGE_MAX),
    ]


@_named("keel::DragCommand")
class DragCommand(ctypes.Structure):
    _fields_ = [
        ("client_node", c_u64 * 2),
        ("handle", c_u32),
        ("action", c_u32),
        ("kind", c_u32),
        ("_reserved", c_u32),
        ("particle", c_u64),
        ("vector", c_f64 * 3),
        ("stiffness", c_f64),
        ("max_force", c_f64),
        ("seq", c_u64),
    ]


STRUCTS = [
    Particle,
    StateHeader,
    SceneHeader,
    SceneItem,
    Stats,
    HeldDrag,
    ControlRequest,
    ControlResponse,
    DragCommand,
]

# docs/protocol.md gives these sizes; a struct that does not match cannot open its service.
for _t, _size in [
    (Particle, 48),
    (StateHeader, 72),
    (SceneHeader, 104),
    (SceneItem, 72),
    (HeldDrag, 24),
    (Stats, 376 + 64 * 24),
    (ControlRequest, 65560),
    (ControlResponse, 1096),
    (DragCommand, 88),
]:
    assert ctypes.sizeof(_t) == _size, (_t.type_name(), ctypes.sizeof(_t), _size)
    assert ctypes.alignment(_t) == 8, _t.type_name()

# ---- enums (docs/protocol.md's value tables) -------------------------------------------------

# updates event ids
UPDATE_STATE, UPDATE_SCENE, UPDATE_STATS, UPDATE_BYE = 1, 2, 3, 4

# control ops
OP_PING, OP_PAUSE, OP_RESUME, OP_STEP, OP_RESET = 1, 2, 3, 4, 5
OP_LOAD_PATH, OP_LOAD_TEXT, OP_SET_RATE, OP_SET_VALUE, OP_SHUTDOWN = 6, 7, 8, 9, 10
OP_RECORD_START, OP_RECORD_STOP = 11, 12

# drag actions and kinds
ACTION_START, ACTION_UPDATE, ACTION_END = 1, 2, 3
KIND_FORCE, KIND_SPRING = 1, 2

# scene item kinds
ITEM_EDGE, ITEM_PIN, ITEM_LINE, ITEM_PLANE = 1, 2, 3, 4
ITEM_PENALTY_LINE, ITEM_GROUND, ITEM_ANCHOR = 5, 6, 7

# drag refusal reasons: code -> (name, words), as keel_proto::refusal
REFUSALS = {
    1: ("layout", "_reserved is not 0 (a wrongly laid-out command)"),
    2: ("unknown_action", "unknown action"),
    3: ("unknown_kind", "unknown kind"),
    4: ("particle_out_of_range", "particle index out of range"),
    5: ("non_finite", "non-finite vector"),
    6: ("force_over_limit", "force above --max-drag-force"),
    7: (
        "stiffness_out_of_range",
        "stiffness not finite, not > 0 or above --max-drag-stiffness",
    ),
    8: ("max_force_out_of_range", "max_force not finite, not > 0 or above --max-drag-force"),
    9: ("target_too_far", "target farther than --max-drag-distance from the origin"),
    10: ("too_many_drags", "too many drags at once"),
    11: ("not_senders_node", "client_node is not the node of the publisher that sent it"),
    12: ("unknown_sender", "the sending publisher is not registered with the drag service"),
    13: ("replay", "the server is a replay, which applies no drags"),
}
REFUSAL_NAMES = {k: v[0] for k, v in REFUSALS.items()}

# ---- service settings (docs/protocol.md's settings tables) ----------------------------------

# keel_proto::services::limits (docs/protocol.md, Limits): 32 drag clients, 16 watchers,
# 4 viewers, 4 drag clients confirming a start, 10 other commands, 2 servers.
MAX_NODES = 64
MAX_SUBSCRIBERS = 20  # state and scene: watchers + viewers
MAX_STATS_SUBSCRIBERS = 24  # watchers + viewers + drag starts
MAX_DRAG_CLIENTS = 36  # drag publishers: drag clients + viewers
MAX_CONTROL_CLIENTS = 62  # every client holds one
DRAG_BUFFER = 64  # HELD_DRAG_SLOTS: one refresh of the most drags a client holds
DEFAULT_DRAG_LEASE_S = 0.5
DRAG_REFRESH_S = 0.1

_NAMESPACE = re.compile(r"^[A-Za-z0-9_-]{1,48}$")


class WireError(RuntimeError):
    """A sample that does not have the layout docs/protocol.md gives."""


def check_namespace(ns: str) -> str:
    if not isinstance(ns, str) or not _NAMESPACE.match(ns):
        raise ValueError(f"namespace `{ns}`: use 1 to 48 characters of A-Z, a-z, 0-9, _ and -")
    return ns


#: keel-proto's DOMAIN_ENV: the iceoryx2 domain of this process (unset or empty: the default).
DOMAIN_ENV = "KEEL_DOMAIN"


def file_prefix(ns: str) -> str:
    """keel-proto's Namespace::file_prefix: `keel.NS.`, or `keel-DOMAIN.NS.` in the domain
    named by $KEEL_DOMAIN (docs/remote.md)."""
    check_namespace(ns)
    domain = os.environ.get(DOMAIN_ENV, "")
    if not domain:
        return f"keel.{ns}."
    if not _NAMESPACE.match(domain):
        raise ValueError(
            f"{DOMAIN_ENV}=`{domain}`: use 1 to 48 characters of A-Z, a-z, 0-9, _ and -"
        )
    return f"keel-{domain}.{ns}."


def slice_bytes(count: int, slice_len: int, element: type, what: str) -> int:
    """The byte length of a slice payload that the header says holds `count` elements.

    iceoryx2's Python package 0.10 reports a slice's `len()` in bytes, not elements (its
    issue #1533); once fixed it reports elements. Either is taken, anything else is a
    WireError: the header's count is never trusted beyond the bytes that are there.
    """
    size = ctypes.sizeof(element)
    if slice_len == count or slice_len == count * size:
        return count * size
    raise WireError(
        f"{what}: the header says {count} elements ({count * size} bytes) but the slice "
        f"holds {slice_len}, neither {count} elements nor {count * size} bytes"
    )


def text_of(buf, length: int) -> str:
    n = max(0, min(int(length), len(buf)))
    return bytes(buf[:n]).decode("utf-8", errors="replace")
