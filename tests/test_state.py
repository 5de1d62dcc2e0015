"""The state directory: atomic saves, safe formats, corrupt files set aside, restarts in-process.

The restart of a real ``mavroute serve`` after SIGKILL is in tests/test_reliability_restart.py.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from fakes import GCS, LAYOUT, Harness, optimum, run, until

from mavroute import state as state_module
from mavroute.link.events import ACCEPTED, DUPLICATE, AttackNotice, FlowRequest
from mavroute.state import Q_INDEX_FILE, STATE_FILE, StateStore

ROUTER = {"route_version": 3, "flows": [[1, 5]], "notices": {"250": [1, 2]},
          "swarm": {"origin": [47.0, 8.0, 100.0], "attacked": [3], "seen": [1, 3, 5]}}
SIGNING = {"timestamp": 12, "streams": [[250, 190, 0, 11]]}


def q_tables(seed=0):
    rng = np.random.default_rng(seed)
    return {5: {"values": rng.normal(size=(254, 254)), "destination": 4,
                "reward": "objective", "algorithm": "sarsa-lambda"}}


def saved(tmp_path, q=None):
    store = StateStore(tmp_path)
    store.save({"router": ROUTER, "signing": SIGNING}, q=q)
    store.close()
    return tmp_path


def corrupt_files(directory):
    return sorted(p.name for p in directory.iterdir() if ".corrupt-" in p.name)


# ---------------------------------------------------------------- the store


def test_save_and_load_round_trip_the_state_and_the_q_arrays_exactly(tmp_path):
    q = q_tables()
    store = StateStore(saved(tmp_path, q))
    loaded = store.load()
    assert loaded["router"] == ROUTER and loaded["signing"] == SIGNING
    np.testing.assert_array_equal(loaded["q"][5]["values"], q[5]["values"])
    assert {k: v for k, v in loaded["q"][5].items() if k != "values"} == \
        {"destination": 4, "reward": "objective", "algorithm": "sarsa-lambda"}


def test_a_save_without_q_keeps_the_previous_q_file(tmp_path):
    store = StateStore(tmp_path)
    store.save({"router": ROUTER, "signing": {}}, q=q_tables())
    store.save({"router": {**ROUTER, "flows": [[1, 5], [7, 4]]}, "signing": {}})
    store.close()
    loaded = StateStore(tmp_path).load()
    assert loaded["router"]["flows"] == [[1, 5], [7, 4]] and 5 in loaded["q"]


def q_index(directory):
    return json.loads((directory / Q_INDEX_FILE).read_text())["tables"]


def test_a_new_q_file_replaces_the_old_one_only_after_the_q_index_names_it(tmp_path):
    store = StateStore(tmp_path)
    store.save({"router": ROUTER, "signing": {}}, q=q_tables(1))
    first = q_index(tmp_path)["5"]["file"]
    store.save({"router": ROUTER, "signing": {}}, q=q_tables(2))
    second = q_index(tmp_path)["5"]["file"]
    assert first != second
    assert sorted(p.name for p in tmp_path.glob("q-*.npy")) == [second]


def test_a_crash_before_the_rename_leaves_the_previous_state(tmp_path, monkeypatch):
    store = StateStore(tmp_path)
    store.save({"router": ROUTER, "signing": {}}, q=q_tables(1))
    real = os.replace

    def crash(src, dst):
        if str(dst).endswith(STATE_FILE):
            raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(state_module.os, "replace", crash)
    with pytest.raises(OSError):
        store.save({"router": {**ROUTER, "flows": []}, "signing": {}}, q=q_tables(2))
    monkeypatch.setattr(state_module.os, "replace", real)
    store.close()
    reopened = StateStore(tmp_path)
    loaded = reopened.load()
    assert loaded["router"]["flows"] == [[1, 5]]
    np.testing.assert_array_equal(loaded["q"][5]["values"], q_tables(1)[5]["values"])
    # The failed save left no temporary file, and no Q file the index does not name.
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [STATE_FILE, Q_INDEX_FILE, "lock", q_index(tmp_path)["5"]["file"]])


def test_a_q_write_that_fails_leaves_the_state_and_no_temporary_file(tmp_path, monkeypatch):
    """ENOSPC on the Q file: state.json (written first, on its own) is on disk; the Q index
    is unchanged; nothing half-written stays behind, whatever the number of retries."""
    store = StateStore(tmp_path)
    store.save({"router": ROUTER, "signing": {}}, q=q_tables(1))
    real = np.save

    def full(f, *args, **kwargs):
        f.write(b"\x93NUMPY partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(state_module.np, "save", full)
    new_router = {**ROUTER, "swarm": {**ROUTER["swarm"], "attacked": [3, 4]}}
    for _ in range(3):
        with pytest.raises(OSError):
            store.save({"router": new_router, "signing": {}}, q=q_tables(2))
    monkeypatch.setattr(state_module.np, "save", real)
    assert not list(tmp_path.glob(".*.tmp"))
    store.close()
    loaded = StateStore(tmp_path).load()
    assert loaded["router"]["swarm"]["attacked"] == [3, 4]
    np.testing.assert_array_equal(loaded["q"][5]["values"], q_tables(1)[5]["values"])


def test_only_the_q_tables_that_changed_are_written_within_the_byte_budget(tmp_path):
    store = StateStore(tmp_path)
    tables = {d: {**q_tables(d)[5], "destination": d} for d in range(1, 9)}
    size = store.save_q(tables)
    one = size // 8
    assert store.save_q(tables) == 0  # nothing changed: nothing written
    tables[3] = {**q_tables(99)[5], "destination": 3}
    assert store.save_q(tables) == one  # one changed: one written
    for d in (1, 2, 4):
        tables[d] = {**q_tables(100 + d)[5], "destination": d}
    assert store.save_q(tables, max_bytes=one) == one and store.q_pending == 2
    assert store.save_q(tables, max_bytes=2 * one) == 2 * one and store.q_pending == 0
    del tables[8]  # a destination no flow needs any more
    store.save_q(tables)
    assert "8" not in q_index(tmp_path) and len(list(tmp_path.glob("q-*.npy"))) == 7
    store.close()
    loaded = StateStore(tmp_path)
    loaded.save_state({"router": ROUTER, "signing": {}})
    q = loaded.load()["q"]
    assert sorted(q) == list(range(1, 8))
    for d in q:
        np.testing.assert_array_equal(q[d]["values"], tables[d]["values"])


def test_a_directory_of_the_older_layout_is_read(tmp_path):
    """state.json naming one q-00000001.npz (the layout before per-destination files)."""
    values = q_tables()[5]["values"]
    with open(tmp_path / "q-00000001.npz", "wb") as f:
        np.savez(f, q_5=values)
    (tmp_path / STATE_FILE).write_text(json.dumps(
        {"format": "mavroute-state", "version": 1, "router": ROUTER, "signing": SIGNING,
         "q_file": "q-00000001.npz", "q": {"5": {"destination": 4, "array": "q_5"}}}))
    store = StateStore(tmp_path)
    loaded = store.load()
    assert loaded["router"] == ROUTER
    np.testing.assert_array_equal(loaded["q"][5]["values"], values)
    store.save_q(loaded["q"])  # the new layout takes over; the old file goes
    assert not (tmp_path / "q-00000001.npz").exists() and "5" in q_index(tmp_path)


@pytest.mark.parametrize("content", [
    b"\x00\xff garbage", b"", b"{\"format\": \"mavroute-state\", \"version\": 1",
    b"[1, 2, 3]", b"{\"format\": \"other\"}",
    b"{\"format\": \"mavroute-state\", \"version\": 99, \"router\": {}, \"signing\": {}, \"q\": {}}",
    b"{\"format\": \"mavroute-state\", \"version\": 1, \"router\": [], \"signing\": {}, \"q\": {}}",
    b"{\"format\": \"mavroute-state\", \"version\": 1, \"router\": {}, \"signing\": {}, \"q\": {},"
    b" \"q_file\": \"../../etc/passwd\"}",
    b"[" * 100_000,
], ids=["binary", "empty", "cut", "list", "other-format", "version", "router-type", "q-path",
        "deep"])
def test_a_corrupt_state_file_is_set_aside_reported_and_loads_as_nothing(tmp_path, content, caplog):
    (tmp_path / STATE_FILE).write_bytes(content)
    store = StateStore(tmp_path)
    with caplog.at_level("ERROR", logger="mavroute.state"):
        assert store.load() is None
    (aside,) = corrupt_files(tmp_path)
    assert aside.startswith("state.json.corrupt-") and not (tmp_path / STATE_FILE).exists()
    assert (tmp_path / aside).read_bytes() == content
    assert "set aside as state.json.corrupt-" in caplog.text and str(tmp_path) in caplog.text
    assert store.set_aside_paths == [tmp_path / aside]


def test_a_corrupt_q_file_is_set_aside_and_the_state_is_used_without_it(tmp_path, caplog):
    saved(tmp_path, q_tables())
    (q_file,) = tmp_path.glob("q-*.npy")
    q_file.write_bytes(b"\x93NUMPY not really an array")
    with caplog.at_level("ERROR", logger="mavroute.state"):
        loaded = StateStore(tmp_path).load()
    assert loaded["router"] == ROUTER and loaded["q"] == {}
    (aside,) = corrupt_files(tmp_path)
    assert aside.startswith(q_file.name + ".corrupt-") and "cannot read the Q-table" in caplog.text


def test_q_files_are_never_unpickled(tmp_path):
    """An object array in the Q file would need pickle to load: it is refused instead."""
    saved(tmp_path, q_tables())
    (q_file,) = tmp_path.glob("q-*.npy")
    with open(q_file, "wb") as f:
        np.save(f, np.array([{"evil": 1}], dtype=object), allow_pickle=True)  # with pickle
    loaded = StateStore(tmp_path).load()
    assert loaded["q"] == {} and len(corrupt_files(tmp_path)) == 1


def test_q_files_of_a_state_set_aside_or_never_named_are_removed(tmp_path):
    saved(tmp_path, q_tables())
    (tmp_path / STATE_FILE).write_bytes(b"corrupt")
    (tmp_path / "q-00000099.npz").write_bytes(b"orphan")
    (tmp_path / "q-007-00000099.npy").write_bytes(b"orphan")
    assert StateStore(tmp_path).load() is None
    assert list(tmp_path.glob("q-*.np?")) == [] and len(corrupt_files(tmp_path)) == 1
    assert not (tmp_path / Q_INDEX_FILE).exists()


def test_two_services_cannot_share_a_state_directory(tmp_path):
    first = StateStore(tmp_path)
    with pytest.raises(OSError, match="in use by another process"):
        StateStore(tmp_path)
    first.close()
    StateStore(tmp_path).close()  # free again


def test_set_aside_never_overwrites_an_earlier_corrupt_file(tmp_path):
    store = StateStore(tmp_path)
    for k in range(3):
        (tmp_path / STATE_FILE).write_bytes(b"bad %d" % k)
        store.set_aside(tmp_path / STATE_FILE, "bad")
    assert len(corrupt_files(tmp_path)) == 3


# ---------------------------------------------------------------- the service with --state-dir


def read_state(directory):
    return json.loads((directory / STATE_FILE).read_text())


def test_an_ack_is_sent_only_once_the_attack_is_on_disk(tmp_path):
    async def body():
        async with Harness(flows=((1, 5),), state_dir=tmp_path) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            gcs = await h.ground()
            on_disk_at_ack = []
            real = gcs._on_datagram

            def spy(data, addr):  # read the disk the moment the ACK arrives
                before = len(gcs.acks())
                real(data, addr)
                if len(gcs.acks()) > before:
                    on_disk_at_ack.append(read_state(tmp_path)["router"]["swarm"]["attacked"])

            gcs.endpoint._on_datagram_cb = spy
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            await until(lambda: gcs.acks(), what="the ACK")
            assert gcs.acks()[0].result == ACCEPTED and on_disk_at_ack == [[3]]
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))  # a retry: DUPLICATE, also durable
            await until(lambda: len(gcs.acks()) == 2, what="the DUPLICATE")
            assert gcs.acks()[1].result == DUPLICATE and on_disk_at_ack == [[3], [3]]

    run(body())


def test_a_restart_with_the_same_state_dir_resumes_attacks_flows_q_and_routes(tmp_path):
    async def first_run():
        async with Harness(flows=((1, 5),), state_dir=tmp_path) as h:
            await h.fly()
            gcs = await h.ground()
            gcs.send(FlowRequest(GCS, 190, 7, 4, 1))
            gcs.send(AttackNotice(GCS, 190, 0, 9, 3, 1))
            await until(lambda: gcs.acks(), what="the ACK")
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            await h.until_chain(7, 4, optimum(7, 4, attacked=[3]))
            router = h.service.router
            return ({f: s.path for f, s in router.flows.items()},
                    {d: router.q_table(d).values.copy() for d in router.q_destinations()},
                    router.route_version)

    async def second_run():
        async with Harness(flows=((1, 5),), state_dir=tmp_path) as h:
            router = h.service.router
            assert router.nodes.attacked == {3} and list(router.flows) == [(1, 5), (7, 4)]
            restored_q = {d: router.q_table(d).values.copy() for d in router.q_destinations()}
            assert router.route_version >= version
            await h.fly(s for s in LAYOUT if s != 3)  # the destroyed UAV stays silent
            for (source, dest), path in paths.items():
                await h.until_chain(source, dest, path)
            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, 0, 9, 3, 1))  # a late retry of the old notice
            await until(lambda: gcs.acks(), what="the ACK")
            assert gcs.acks()[0].result == DUPLICATE
            return restored_q

    paths, q, version = run(first_run())
    restored_q = run(second_run())
    assert sorted(restored_q) == sorted(q) == [4, 5]
    for dest in q:
        np.testing.assert_array_equal(restored_q[dest], q[dest])


def test_a_corrupt_state_file_makes_the_service_start_clean_and_say_so(tmp_path, caplog):
    (tmp_path / STATE_FILE).write_text('{"format": "mavroute-state", "version": 1, "router": '
                                       '{"flows": [[1]]}, "signing": {}, "q": {}}')

    async def body():
        with caplog.at_level("ERROR", logger="mavroute.state"):
            async with Harness(flows=((1, 5),), state_dir=tmp_path) as h:
                assert list(h.service.router.flows) == [(1, 5)]
                assert not h.service.router.nodes.attacked
                assert h.service.counters["state_set_aside"] == 1
                assert "set aside 1" in h.service.status_line()
                await until(lambda: (tmp_path / STATE_FILE).exists(), what="a fresh save")
        assert read_state(tmp_path)["router"]["flows"] == [[1, 5]]

    run(body())
    assert len(corrupt_files(tmp_path)) == 1
    assert "router state" in caplog.text and "set aside" in caplog.text


def test_a_failing_disk_holds_the_ack_until_the_state_is_on_disk(tmp_path, monkeypatch):
    """An ACCEPTED ack promises the notice is on disk: while state.json cannot be written it
    is held (the save is retried, the sender retries too), and sent once the disk takes it."""
    async def body():
        async with Harness(flows=((1, 5),), state_dir=tmp_path) as h:
            await h.fly()
            store = h.service.store
            real = store.save_state

            def full(*args, **kwargs):
                raise OSError(28, "No space left on device")

            monkeypatch.setattr(store, "save_state", full)
            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            await until(lambda: h.service.counters["state_save_failed"] >= 2,
                        what="a failed save and its retry")
            assert h.service.router.nodes.attacked == {3}  # applied, routing goes on
            assert gcs.acks() == [] and h.service.held_acks == 1
            monkeypatch.setattr(store, "save_state", real)  # the disk has room again
            await until(lambda: gcs.acks(), what="the ACK once the state is on disk")
            assert gcs.acks()[0].result == ACCEPTED
            assert read_state(tmp_path)["router"]["swarm"]["attacked"] == [3]

    run(body())


def test_a_burst_of_changes_is_saved_far_fewer_times_than_it_changed(tmp_path):
    async def body():
        async with Harness(flows=(), state_dir=tmp_path) as h:
            await h.fly()
            await until(lambda: h.service.counters["state_saves"] >= 1, what="the first save")
            gcs = await h.ground()
            before_saves = h.service.counters["state_saves"]
            before = h.service.router.state_version
            for seq in range(200):
                gcs.send(AttackNotice(GCS, 190, 0, seq, 1 + seq % 7, seq % 2))
            await until(lambda: len(gcs.acks()) == 200, what="200 ACKs")
            changes = h.service.router.state_version - before
            saves = h.service.counters["state_saves"] - before_saves
            assert changes >= 200 and saves < changes / 4
            assert all(a.result == ACCEPTED for a in gcs.acks())

    run(body())
