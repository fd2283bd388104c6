"""The wire format: every message that crosses between processes, defined once.

Each message is a frozen pydantic model (the schema) and travels as one msgpack array::

    [version, kind, sender, seq, stamp, <the kind's own fields in declaration order>]

Arrays travel as ``[shape, raw little-endian float64 bytes]``, tuples as arrays, dicts as
maps. Sender id 0 is infrastructure (plant, launcher, CLI); robots are 1..N. docs/wire.md
gives every kind's fields, units and keys.

One way in, one way out:

* a message is validated once, where its bytes arrive: :func:`decode` picks the kind's one
  decoder (:data:`DECODERS`) and raises :class:`~fdir.netem.errors.WireError` with a stable
  ``reason`` from :data:`REASONS`; receivers drop, count and log through a
  :class:`RejectCounter`;
* a message made in process is trusted: by keyword (pydantic checks the same rules, for
  the messages of commands and tests) or, on a hot path, by ``trusted_*`` / :func:`build`
  (no check);
* :func:`encode` is the one encoder.

The modules: :mod:`~fdir.netem.wire.base` (the header, the rules' building blocks, the array
form), :mod:`~fdir.netem.wire.tick` (the kinds of a robot's tick, decoded by hand),
:mod:`~fdir.netem.wire.team` (the others, decoded by the schema) and
:mod:`~fdir.netem.wire.codec` (encode, decode, the key check, the reject counter).
"""

from fdir.netem.wire.base import (
    MAX_ROBOT_ID,
    REASONS,
    WIRE_VERSION,
    Array,
    FloatArray,
    Limits,
    Message,
    build,
)
from fdir.netem.wire.codec import (
    DECODERS,
    FIELDS,
    KINDS,
    RejectCounter,
    check_key,
    decode,
    encode,
)
from fdir.netem.wire.team import (
    Control,
    Event,
    FaultAck,
    FaultCommand,
    NetCommand,
    Plain,
    PlantReport,
    ProcCommand,
    ProcInfo,
    Report,
    Scalar,
    Status,
    Truth,
)
from fdir.netem.wire.tick import (
    Input,
    Measurement,
    Measurements,
    YHat,
    trusted_input,
    trusted_measurements,
    trusted_yhat,
)

__all__ = [
    "DECODERS",
    "FIELDS",
    "KINDS",
    "MAX_ROBOT_ID",
    "REASONS",
    "WIRE_VERSION",
    "Array",
    "Control",
    "Event",
    "FaultAck",
    "FaultCommand",
    "FloatArray",
    "Input",
    "Limits",
    "Measurement",
    "Measurements",
    "Message",
    "NetCommand",
    "Plain",
    "PlantReport",
    "ProcCommand",
    "ProcInfo",
    "RejectCounter",
    "Report",
    "Scalar",
    "Status",
    "Truth",
    "YHat",
    "build",
    "check_key",
    "decode",
    "encode",
    "trusted_input",
    "trusted_measurements",
    "trusted_yhat",
]
