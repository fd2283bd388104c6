"""Every process of a team answers on its own queryable, ``fdir/<team>/proc/<role>/<id>``,
so a team started by hand on several hosts can be found and stopped by name through its
router (``fdir status|inject|net|down --connect ENDPOINT --team NAME``).

``ProcCommand(info)`` gets a :class:`~fdir.netem.wire.ProcInfo` (who, where, what it runs,
its state now); ``ProcCommand(stop)`` gets one with ``stopping = True``, and the process
then stops as on a launcher's ``Control(stop)``. ``ProcCommand(readmit)`` (a robot back
after its exclusion, to its teammates) is handed to the process, which decides by the
scenario's rejoin rule; the answer's ``readmitting`` says whether it agreed.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable
from typing import Any

from fdir.cli.procs.runspec import RunSpec
from fdir.netem import keys
from fdir.netem.transport import Subscription, Transport
from fdir.netem.wire import FaultAck, Message, ProcCommand, ProcInfo

_log = logging.getLogger("fdir.proc")

def declare_proc_queryable(
    transport: Transport,
    spec: RunSpec,
    robot: int,
    state: Callable[[], dict[str, Any]],
    on_stop: Callable[[], None],
    on_readmit: Callable[[ProcCommand], None] | None = None,
) -> Subscription:
    """Answer ProcCommands for this process (``robot`` 0: the plant). ``state()`` gives the
    fields that change (``t``, ``members``, ``isolated``, ``causes``, ``readmitting``,
    ``network``); ``on_stop`` is called once the stop answer is built, ``on_readmit`` before
    the answer to a readmit is built (both on the dispatch the transport uses: quick)."""
    role = "robot" if robot else "plant"
    sc = spec.scenario
    host = socket.gethostname()[:255]
    stopping = False

    def handle(_key: str, msg: Message) -> Message:
        nonlocal stopping
        if not isinstance(msg, ProcCommand):
            return FaultAck(ok=False, message=f"expected a ProcCommand, got {type(msg).__name__}")
        if msg.action == "stop" and not stopping:
            stopping = True
            _log.info("%s: asked to stop over %s", role if not robot else f"robot {robot}",
                      keys.proc(spec.team, role, robot))
            on_stop()
        if msg.action == "readmit" and on_readmit is not None and msg.robot != robot:
            on_readmit(msg)
        return ProcInfo(
            sender=robot, role=role, robot=robot, pid=os.getpid(), host=host,
            mode=spec.mode.value, speed=spec.speed, robots=sc.ids, dim=sc.dim, dt=sc.dt,
            status_hz=spec.status_hz, stopping=stopping, rejoin=sc.team.rejoin, **state(),
        )

    return transport.declare_queryable(keys.proc(spec.team, role, robot), handle)
