"""common/storage.py and deploy/rundir/storage.py against an S3-compatible server
(moto on 127.0.0.1): atomic writes, the conditional create a lease rests on,
the lease itself, the mirror's upload order, and local copies."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from batches import random_batch

from common import storage, wire
from common.config import ReplayConfig
from deploy.rundir import storage as run_storage
from deploy.rundir.checkpoint import RUN_KIND
from deploy.rundir.layout import CONFIG_FILE, LOCK_FILE, RunDirError, snapshot_name
from replay.shard import ReplayShard


def test_uris_and_local_paths_are_told_apart():
    assert storage.is_uri("s3://b/p") and storage.is_uri("gs://b") and storage.is_uri("memory://x")
    assert not storage.is_uri("runs/a") and not storage.is_uri("/tmp/x") and not storage.is_uri("file:///tmp/x")
    assert not storage.is_uri("weird:name/x")
    assert storage.join("s3://b/p/", "checkpoint", "run.msgpack") == "s3://b/p/checkpoint/run.msgpack"
    assert storage.join("file:///tmp/r", "a") == "/tmp/r/a"


def test_a_scheme_without_its_library_is_one_line_naming_the_extra():
    with pytest.raises(storage.StorageError, match="nosuchscheme"):
        storage.exists("nosuchscheme://bucket/x")


def test_a_failed_write_leaves_the_object_as_it_was(bucket):
    where = storage.join(bucket, "run", "a.bin")
    storage.write_bytes(where, b"first")
    big = os.urandom(6 * 2**20)  # past s3fs's 5 MiB block: a multipart upload, aborted
    with pytest.raises(RuntimeError):
        with storage.atomic_writer(where) as f:
            f.write(big)
            f.write(big)
            raise RuntimeError("the disk, the network, a bug")
    assert storage.read_bounded(where, 100) == b"first"
    with pytest.raises(RuntimeError):
        with storage.atomic_writer(storage.join(bucket, "run", "new.bin")) as f:
            f.write(b"partial")
            raise RuntimeError("stop")
    assert not storage.exists(storage.join(bucket, "run", "new.bin"))
    with storage.atomic_writer(where) as f:
        f.write(big)
        f.write(big)
    assert storage.listdir(storage.join(bucket, "run")) == {"a.bin": 2 * len(big)}


def test_reads_are_bounded(bucket):
    where = storage.join(bucket, "big.json")
    storage.write_bytes(where, b"x" * 1000)
    with pytest.raises(OSError, match="larger than"):
        storage.read_bounded(where, 999, "a lock")


def test_create_exclusive_lets_one_writer_win(bucket):
    where = storage.join(bucket, "lock")
    assert storage.create_exclusive(where, b"one")
    assert not storage.create_exclusive(where, b"two")
    assert storage.read_bounded(where, 10) == b"one"


def test_a_replay_snapshot_round_trips_through_the_store(bucket):
    config = ReplayConfig(num_shards=1, capacity=64, min_size=1, samples_per_insert=0.0)
    shard = ReplayShard(config, (3,), seed=0, run_id="r1")
    n = 40
    shard.insert(random_batch(n, 3))
    where = storage.join(bucket, "run", snapshot_name(0))
    shard.save(where)
    again = ReplayShard(config, (3,), seed=1, run_id="r1")
    again.restore(where)
    assert again.size == n and again.snapshot() == shard.snapshot()


def test_the_lease_refuses_a_second_holder_and_takes_over_a_dead_ones(bucket):
    uri = storage.join(bucket, "run")
    first = run_storage.Lease(uri)
    first.acquire()
    with pytest.raises(RunDirError, match=r"in use by a running qfleet \(pid \d+ on .*lease renewed 0 s ago\)"):
        run_storage.Lease(uri).acquire()
    first.release()
    assert not storage.exists(storage.join(uri, LOCK_FILE))

    # A holder on this host whose process is gone (a SIGKILLed train): taken over at once.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    body = {"token": "t", "host": os.uname().nodename, "pid": dead.pid, "renewed": time.time()}
    storage.write_bytes(storage.join(uri, LOCK_FILE), json.dumps(body).encode())
    taker = run_storage.Lease(uri)
    taker.acquire()
    assert json.loads(storage.read_bounded(storage.join(uri, LOCK_FILE), 4096))["token"] == taker.token
    taker.release()

    # One on another host: held while its lease is renewed, taken over once it has run out.
    body = {"token": "t", "host": "another-host", "pid": 1, "renewed": time.time()}
    storage.write_bytes(storage.join(uri, LOCK_FILE), json.dumps(body).encode())
    with pytest.raises(RunDirError, match="pid 1 on another-host"):
        run_storage.Lease(uri).acquire()
    body["renewed"] = time.time() - run_storage.LEASE_S - 1
    storage.write_bytes(storage.join(uri, LOCK_FILE), json.dumps(body).encode())
    run_storage.Lease(uri).acquire()


def pointer_to(learner_file: str) -> bytes:
    """A checkpoint/run.msgpack naming `learner_file` (the mirror reads only that field)."""
    return wire.encode(RUN_KIND, {"learner_file": learner_file})


def test_the_mirror_uploads_what_changed_names_last_and_removes_what_went(bucket, tmp_path, monkeypatch):
    uri = storage.join(bucket, "run")
    (tmp_path / "checkpoint").mkdir()
    (tmp_path / "checkpoint" / "learner-10.msgpack").write_bytes(b"L10")
    (tmp_path / "checkpoint" / "run.msgpack").write_bytes(pointer_to("learner-10.msgpack"))
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / ".summary.json.123.tmp").write_text("half")  # an atomic write's temporary: never uploaded
    uploaded = []
    real_put, real_write = storage.put_file, storage.write_bytes
    monkeypatch.setattr(
        storage, "put_file", lambda local, where: (uploaded.append(where.rsplit("/run/", 1)[1]), real_put(local, where))
    )
    monkeypatch.setattr(
        storage,
        "write_bytes",
        lambda where, data: (uploaded.append(where.rsplit("/run/", 1)[1]), real_write(where, data)),
    )

    mirror = run_storage.Mirror(uri, tmp_path)
    mirror.sync()
    assert uploaded == ["checkpoint/learner-10.msgpack", "checkpoint/run.msgpack", "summary.json"]
    uploaded.clear()
    mirror.sync()
    assert uploaded == []  # nothing changed
    (tmp_path / "checkpoint" / "learner-20.msgpack").write_bytes(b"L20")
    (tmp_path / "checkpoint" / "run.msgpack").write_bytes(pointer_to("learner-20.msgpack"))
    (tmp_path / "checkpoint" / "learner-10.msgpack").unlink()
    mirror.sync()
    # The new learner file before the checkpoint that names it; the old one removed only after.
    assert uploaded == ["checkpoint/learner-20.msgpack", "checkpoint/run.msgpack"]
    assert set(storage.listdir(uri)) == {"checkpoint/learner-20.msgpack", "checkpoint/run.msgpack", "summary.json"}

    # A pointer naming a learner file the listing did not see (a checkpoint
    # written between the two): not uploaded, and the file the store's
    # pointer names is kept, so the store's checkpoint stays whole.
    uploaded.clear()
    (tmp_path / "checkpoint" / "run.msgpack").write_bytes(pointer_to("learner-30.msgpack"))
    (tmp_path / "checkpoint" / "learner-20.msgpack").unlink()
    mirror.sync()
    assert uploaded == []
    stored = wire.decode(storage.read_bounded(storage.join(uri, "checkpoint/run.msgpack"), 4096), RUN_KIND)
    assert stored["learner_file"] == "learner-20.msgpack" and "checkpoint/learner-20.msgpack" in storage.listdir(uri)
    (tmp_path / "checkpoint" / "learner-30.msgpack").write_bytes(b"L30")
    mirror.sync()  # the next sync: both, in order, and learner-20 goes only after
    assert uploaded == ["checkpoint/learner-30.msgpack", "checkpoint/run.msgpack"]
    assert set(storage.listdir(uri)) == {"checkpoint/learner-30.msgpack", "checkpoint/run.msgpack", "summary.json"}


def test_a_renewal_after_another_process_took_the_lease_over_is_refused(bucket):
    uri = storage.join(bucket, "run")
    ours = run_storage.Lease(uri)
    ours.acquire()
    ours.renew()
    body = {"token": "theirs", "host": "another-host", "pid": 1, "renewed": time.time()}
    storage.write_bytes(storage.join(uri, LOCK_FILE), json.dumps(body).encode())
    with pytest.raises(run_storage.LeaseLost, match="another process took over"):
        ours.renew()
    ours.release()  # not ours any more: left alone
    assert json.loads(storage.read_bounded(storage.join(uri, LOCK_FILE), 4096))["token"] == "theirs"


def test_claim_refuses_a_prefix_holding_a_run_and_local_copy_reads_one(bucket):
    uri = storage.join(bucket, "run")
    with run_storage.claim_remote(uri) as local:
        assert storage.exists(storage.join(uri, LOCK_FILE))  # leased for the command's life
        (local / CONFIG_FILE).write_text('{"a": 1}')
        (local / "summary.json").write_text('{"solved": true}')
    assert not storage.exists(storage.join(uri, LOCK_FILE)) and not local.exists()
    assert set(storage.listdir(uri)) == {CONFIG_FILE, "summary.json"}
    with pytest.raises(RunDirError, match="holds an earlier run .*qfleet resume"):
        run_storage.claim_remote(uri)
    with run_storage.local_copy(uri) as copy:
        assert json.loads((copy / "summary.json").read_text()) == {"solved": True}
    with pytest.raises(RunDirError, match="holds no run"):
        with run_storage.local_copy(storage.join(bucket, "empty")):
            pass
    with run_storage.lock_remote(uri) as local:
        assert (local / CONFIG_FILE).read_text() == '{"a": 1}'
    assert set(storage.listdir(uri)) == {CONFIG_FILE, "summary.json"}  # nothing changed, nothing rewritten
