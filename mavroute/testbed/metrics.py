"""What the packets say, sans-IO: delivery, delay and the data-plane recovery of each flow.

Every flow packet carries its flow index, its seq and its send time; the receiver notes the
arrival time. With the attack at ``t_a`` (the instant the targets were silenced):

* ``delivery_before``: the fraction delivered of the packets sent before ``t_a``;
* ``recovery_s``: from ``t_a`` to the arrival of the first packet *sent after* ``t_a`` that
  arrived. A destroyed UAV forwards nothing from ``t_a`` on, so that packet took a path that
  avoids every destroyed UAV; None when none arrived;
* ``delivery_during`` and ``lost_in_recovery``: the packets sent from ``t_a`` until that
  packet was sent;
* ``delivery_after``: the packets sent from then to the end (from ``t_a`` when none arrived);
* delays (ms, mean and p95) of the packets sent before ``t_a`` and of those after recovery.

Packets sent in the last ``drain_s`` before the end are left out (they may still be queued).

Examples
--------
>>> sent = [(i, i * 0.1) for i in range(100)]            # 10 Hz for 10 s
>>> got = {i: t + 0.01 for i, t in sent if not 50 <= i < 70}   # lost from 5.0 s to 7.0 s
>>> m = flow_metrics(sent, got, attack_s=5.0, end_s=10.0, drain_s=0.5)
>>> m["delivery_before"], m["recovery_s"], m["lost_in_recovery"], m["delivery_after"]
(1.0, 2.01, 20, 1.0)
"""

from __future__ import annotations

import math


def _delays_ms(seqs, sent_at, received) -> dict:
    delays = sorted((received[s] - sent_at[s]) * 1e3 for s in seqs if s in received)
    if not delays:
        return {"mean": None, "p95": None}
    p95 = delays[min(len(delays) - 1, math.ceil(0.95 * len(delays)) - 1)]
    return {"mean": round(sum(delays) / len(delays), 3), "p95": round(p95, 3)}


def _ratio(seqs, received):
    return None if not seqs else round(sum(s in received for s in seqs) / len(seqs), 4)


def flow_metrics(sent, received: dict, attack_s: float | None, end_s: float,
                 drain_s: float = 1.0) -> dict:
    """The metrics above for one flow.

    ``sent`` is [(seq, send time)], ``received`` {seq: arrival time}, in one clock;
    ``attack_s`` None measures without an attack (everything is "before").
    """
    sent = [(s, t) for s, t in sent if t <= end_s - drain_s]
    sent_at = dict(sent)
    cut = math.inf if attack_s is None else attack_s
    before = [s for s, t in sent if t < cut]
    later = [(s, t) for s, t in sent if t >= cut]
    first = next(((s, t) for s, t in later if s in received), None)
    out = {"sent": len(sent), "received": sum(s in received for s, _ in sent),
           "sent_before": len(before), "delivery_before": _ratio(before, received),
           "delay_before_ms": _delays_ms(before, sent_at, received)}
    if attack_s is None:
        return out
    if first is None:
        during, after, recovery = [s for s, _ in later], [], None
    else:
        during = [s for s, t in later if t < first[1]]
        after = [s for s, t in later if t >= first[1]]
        recovery = round(received[first[0]] - attack_s, 4)
    out.update(recovery_s=recovery, delivery_during=_ratio(during, received),
               lost_in_recovery=sum(s not in received for s in during),
               delivery_after=_ratio(after if first is not None else during, received),
               delay_after_ms=_delays_ms(after, sent_at, received))
    return out
