"""route_version through wall-clock steps and restarts, over loopback against the service.

A forward step of the wall clock (14 years, for a second and a half) made one notice's
version 2^32 - 1, where versions saturated; restored from ``--state-dir`` with the clock set
right, every later recompute carried 2^32 - 1 again, so a UAV could no longer tell a new
entry from an old one. Versions now read the wall clock only for a run's first version and
wrap from 2^32 - 1 to 1, which receivers compare by the wrap rule.
"""

from __future__ import annotations

import json

from fakes import FRAME, GCS, LAYOUT, Harness, SteppedWall, optimum, run, until

from mavroute.link.events import ACCEPTED, AttackNotice, route_version_older
from mavroute.state import STATE_FILE

YEAR_S = 365.25 * 24 * 3600
UINT32_MAX = 0xFFFF_FFFF


def newest_version(h) -> int:
    return h.uavs[1].routes[5].route_version


async def notice(h, seq, target, state):
    gcs = h.gcs or await h.ground()
    acks = len(gcs.acks())
    gcs.send(AttackNotice(GCS, 190, 0, seq, target, state))
    await until(lambda: len(gcs.acks()) > acks, what=f"the ACK of notice {seq}")
    assert gcs.acks()[-1].result == ACCEPTED


def test_a_forward_clock_step_does_not_freeze_route_version(tmp_path):
    wall = SteppedWall()
    state_dir = tmp_path / "state"
    config = dict(flows=((1, 5),), state_dir=str(state_dir), origin=FRAME)

    async def first_run():
        async with Harness(wall=wall, **config) as h:
            await h.fly()
            await h.until_chain(1, 5, optimum(1, 5))
            before = newest_version(h)
            wall.step_s = 14 * YEAR_S  # for about a second and a half
            await notice(h, 1, 3, 1)
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            stepped = newest_version(h)
            wall.step_s = 0.0
            assert route_version_older(before, stepped)
            assert stepped - before < 100 and stepped != UINT32_MAX
            await notice(h, 2, 3, 0)
            await h.until_chain(1, 5, optimum(1, 5))
            return newest_version(h)

    last = run(first_run())
    assert json.loads((state_dir / STATE_FILE).read_text())["router"]["route_version"] == last

    async def restarted():
        async with Harness(wall=wall, **config) as h:
            await h.fly()
            await h.until_chain(1, 5, optimum(1, 5))
            first = newest_version(h)
            assert route_version_older(last, first)
            await notice(h, 3, 4, 1)
            await h.until_chain(1, 5, optimum(1, 5, attacked=[4]))
            assert route_version_older(first, newest_version(h))

    run(restarted())


def test_a_state_left_at_2_32_minus_1_routes_on_by_the_wrap_rule(tmp_path):
    """A state directory written while versions saturated holds 2^32 - 1: after the restart
    versions go on past it (they wrap), and the fake UAVs, which keep only versions that are
    not older by the wrap rule, take every new entry."""
    state_dir = tmp_path / "state"
    config = dict(flows=((1, 5),), state_dir=str(state_dir), origin=FRAME)

    async def first_run():
        async with Harness(**config) as h:
            await h.fly()
            await h.until_chain(1, 5, optimum(1, 5))

    run(first_run())
    path = state_dir / STATE_FILE
    doc = json.loads(path.read_text())
    doc["router"]["route_version"] = UINT32_MAX
    path.write_text(json.dumps(doc))

    async def restarted():
        async with Harness(**config) as h:
            await h.fly()
            await h.until_chain(1, 5, optimum(1, 5))
            first = newest_version(h)
            assert first != UINT32_MAX and route_version_older(UINT32_MAX, first)
            await notice(h, 1, 3, 1)
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            second = newest_version(h)
            assert second != first and route_version_older(first, second)

    run(restarted())
