"""What ``fdir agent --lease L`` (and ``fdir plant --lease L``) promises, and the zenoh
session lease that keeps the promise.

``L`` is the deadline for the team's verdict on a host that went silent (its cable pulled,
its machine frozen): every teammate has excluded that robot through its liveliness token
within ``L`` of its last message. Zenoh's own lease (``transport/link/tx/lease``) is only the
first part of that: the router drops the link one *session* lease after the last message it
had from the host (it is the host's lease, announced to the router, that counts). After
that come, one after the other:

- the router's close of the dead link: zenoh lets it flush what is queued for one
  keep-alive interval (fdir sessions send one at least every
  :data:`~fdir.netem.zconfig.KEEP_ALIVE_INTERVAL_MS`) before it withdraws the host's tokens;
- each teammate's confirmation of the loss (:data:`CONFIRM_S`, while it still sees the
  plant's token: a router restart withdraws every token, the plant's among them, in one
  burst, and that must not exclude anybody);
- the teammate's next tick, where the exclusion is made (and, under the resize rule
  ``agreement``, the team re-forms: each healthy member confirms at that same tick), and the
  scheduling of a busy host (:data:`ACT_S`).

So the session lease is ``L`` minus those (:func:`session_lease`). The team's re-forming
follows the scenario's resize rule: under ``paper`` it waits Δ_d,max after the exclusion by
design, which no lease covers.
"""

from __future__ import annotations

from fdir.netem.zconfig import KEEP_ALIVE_INTERVAL_MS

# A teammate's token gone while the plant's is up counts as gone after this long: the burst
# of undeclarations of a router restart (the plant's among them) takes milliseconds.
CONFIRM_S = 0.2
CLOSE_S = KEEP_ALIVE_INTERVAL_MS / 1000  # the router's flush of the dead link, at most
ACT_S = 0.2  # the teammate's next tick, and a busy host's scheduling
MARGIN_S = CLOSE_S + CONFIRM_S + ACT_S  # 0.5 s
# The session lease must stay longer than the margin (a robot is dropped after a silence of
# a session lease: below half a second, a busy machine's pause would look like a cut cable).
MIN_LEASE_S = 2 * MARGIN_S


def session_lease(lease: float) -> float:
    """The zenoh session lease (s) that makes a host silent since ``lease`` s excluded by
    every teammate: ``lease`` minus :data:`MARGIN_S`. ValueError below :data:`MIN_LEASE_S`."""
    if not lease >= MIN_LEASE_S:
        raise ValueError(f"--lease {lease:g}: at least {MIN_LEASE_S:g} s (the router drops a "
                         f"silent host after the lease minus {MARGIN_S:g} s, the time its "
                         f"teammates need to confirm and act on the loss)")
    return round(lease - MARGIN_S, 3)
