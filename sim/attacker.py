"""The deliberate attacker: notify the service of the destroyed UAVs, retry until ACKed.

Sans-IO. The targets are the top-K NIRM UAVs (eq. (8)-(10)), never a flow's source or
destination: :func:`mavroute.importance.attack_targets`, as the simulator's swarm picks them.
Each target's ROUTE_ATTACK_NOTICE is one :class:`mavroute.client.NoticeExchange`, the
exchange ``mavroute notice`` drives, so the simulated attacker follows the operator's rules: a
random seq renewed on a collision, ``time_usec`` fixed when the notice is made, retries after
:func:`mavroute.client.retry_delay_s` until the ACK or ``timeout_s``.
:meth:`Attacker.due` gives the packets to send now, :meth:`Attacker.receive` reads the answers.
"""

from __future__ import annotations

from collections.abc import Iterable

from mavroute.client import DEFAULT_TIMEOUT_S, TIMEOUT, NoticeExchange, new_seq
from mavroute.link.codec import Codec
from mavroute.link.events import STATE_ATTACKED, AttackAck


class Attacker:
    """The notices of one attacker sysid, each an exchange over the attacker's one codec.

    Examples
    --------
    >>> service = Codec(245, 191)
    >>> a = Attacker(Codec(250, 1), timeout_s=1.0)
    >>> a.notify([7], now_s=0.0, time_usec=0)
    >>> [notice] = [e for p in a.due(0.0) for e in service.receive(p, "attacker")]
    >>> notice.attacked_system, a.due(0.1), len(a.due(0.2))
    (7, [], 1)
    >>> a.due(1.1), a.given_up(1.1), a.settled(1.1)
    ([], [7], True)
    """

    def __init__(self, codec: Codec, timeout_s: float = DEFAULT_TIMEOUT_S):
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.codec = codec
        self.timeout_s = timeout_s
        self.notices: list[NoticeExchange] = []
        """Every notice made, in order."""

    def notify(self, targets: Iterable[int], now_s: float, time_usec: int) -> None:
        """Make a notice for each target (``time_usec``: UNIX time now); :meth:`due` sends them."""
        del now_s  # made now, first sent by the next due()
        for target in targets:
            self.notices.append(NoticeExchange(
                self.codec, int(target), STATE_ATTACKED, seq=self._fresh_seq(),
                time_usec=time_usec, timeout_s=self.timeout_s, renew_seq=self._fresh_seq))

    def due(self, now_s: float) -> list[bytes]:
        """The packets to send at ``now_s``: first sends and the retries that are due."""
        return [n.send(now_s) for n in self.notices
                if not n.expire(now_s) and now_s >= n.next_send_at()]

    def receive(self, datagram: bytes, peer: object, now_s: float) -> list[AttackAck]:
        """Read one datagram; the ACKs in it that settled a notice of ours."""
        settled = []
        for event in self.codec.receive(datagram, peer):
            if any(n.on_event(event, now_s) for n in self.notices):
                settled.append(event)
        return settled

    def settled(self, now_s: float) -> bool:
        """True when every notice is acknowledged or timed out."""
        return all(n.expire(now_s) for n in self.notices)

    @property
    def acked(self) -> list[int]:
        """Targets whose notice was acknowledged."""
        return [n.notice.attacked_system for n in self.notices if n.acked_s is not None]

    def given_up(self, now_s: float) -> list[int]:
        """Targets whose notice timed out without an ACK."""
        return [n.notice.attacked_system for n in self.notices
                if n.expire(now_s) and n.result == TIMEOUT]

    def _fresh_seq(self) -> int:
        """A random seq (:func:`mavroute.client.new_seq`) no open notice of ours holds."""
        held = {n.notice.seq for n in self.notices if not n.done}
        while (seq := new_seq()) in held:
            pass
        return seq
