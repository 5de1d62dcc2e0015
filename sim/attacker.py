"""The deliberate attacker: notify the service of the destroyed UAVs, retry until ACKed.

Sans-IO. The targets are the top-K NIRM UAVs (eq. (8)-(10)), never a flow's source or
destination: :func:`mavroute.importance.attack_targets`, as the simulator's swarm picks them.
:class:`Attacker` keeps one pending ROUTE_ATTACK_NOTICE per target: :meth:`Attacker.due` says
which notices to (re)send now, :meth:`Attacker.on_ack` settles one. A notice is re-sent every
``retry_interval_s`` until it is acknowledged or has been re-sent ``max_retries`` times, after
which it is given up.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from mavroute.ids import NOTIFIER_SYSID
from mavroute.link.events import STATE_ATTACKED, AttackAck, AttackNotice


@dataclass
class PendingNotice:
    """One notice and its delivery state."""

    seq: int
    attacked_system: int
    first_sent_s: float | None = None
    last_sent_s: float | None = None
    sends: int = 0
    acked_s: float | None = None
    result: int | None = None
    """ROUTE_ATTACK_ACK.result once acknowledged."""

    @property
    def retries(self) -> int:
        return max(0, self.sends - 1)


class Attacker:
    """Notice bookkeeping of one attacker sysid.

    Examples
    --------
    >>> a = Attacker(retry_interval_s=0.5, max_retries=2)
    >>> a.notify([7], now_s=0.0)
    >>> [n.attacked_system for n in a.due(0.0)], a.due(0.1)
    ([7], [])
    >>> len(a.due(0.6)), len(a.due(1.2)), a.given_up(1.3), a.due(9.9), a.given_up(9.9)
    (1, 1, [], [], [7])
    """

    def __init__(self, sysid: int = NOTIFIER_SYSID, compid: int = 1,
                 retry_interval_s: float = 0.2, max_retries: int = 10):
        if retry_interval_s <= 0 or max_retries < 0:
            raise ValueError("retry_interval_s must be > 0 and max_retries >= 0")
        self.sysid, self.compid = sysid, compid
        self.retry_interval_s = retry_interval_s
        self.max_retries = max_retries
        self.notices: dict[int, PendingNotice] = {}
        """seq -> notice."""
        self._next_seq = 0

    def notify(self, targets: Iterable[int], now_s: float) -> None:
        """Queue a notice for each target; the next :meth:`due` sends them."""
        del now_s  # queued now, stamped when sent
        for target in targets:
            self.notices[self._next_seq] = PendingNotice(self._next_seq, int(target))
            self._next_seq = (self._next_seq + 1) % 65536

    def due(self, now_s: float, time_usec: int = 0) -> list[AttackNotice]:
        """The notices to send at ``now_s``: first sends and retries whose interval passed.

        ``time_usec`` (UNIX epoch) goes into the notices' time of detection.
        """
        out = []
        for n in self.notices.values():
            if n.acked_s is not None or n.sends > self.max_retries:
                continue
            if n.last_sent_s is not None and now_s - n.last_sent_s < self.retry_interval_s:
                continue
            if n.first_sent_s is None:
                n.first_sent_s = now_s
            n.last_sent_s = now_s
            n.sends += 1
            out.append(AttackNotice(self.sysid, self.compid, time_usec=time_usec, seq=n.seq,
                                    attacked_system=n.attacked_system, state=STATE_ATTACKED))
        return out

    def on_ack(self, ack: AttackAck, now_s: float) -> bool:
        """Settle the notice ``ack`` answers. False for an ack that matches no open notice."""
        n = self.notices.get(ack.seq)
        if n is None or n.attacked_system != ack.attacked_system or n.acked_s is not None:
            return False
        n.acked_s, n.result = now_s, ack.result
        return True

    def _gave_up(self, n: PendingNotice, now_s: float) -> bool:
        """No ACK, no retry left, and the last send has had its interval to be answered."""
        return (n.acked_s is None and n.sends > self.max_retries
                and now_s - n.last_sent_s >= self.retry_interval_s)

    def settled(self, now_s: float) -> bool:
        """True when every notice is acknowledged or given up."""
        return all(n.acked_s is not None or self._gave_up(n, now_s)
                   for n in self.notices.values())

    @property
    def acked(self) -> list[int]:
        return [n.attacked_system for n in self.notices.values() if n.acked_s is not None]

    def given_up(self, now_s: float) -> list[int]:
        """Targets whose notice ran out of retries without an ACK."""
        return [n.attacked_system for n in self.notices.values() if self._gave_up(n, now_s)]
