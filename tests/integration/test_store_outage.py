"""A run's object store that stops answering (its S3 endpoint SIGSTOPped, a
moto server of the test's own): the run stops cleanly within
run.storage_grace_s, its checkpoint and summary kept in a local copy named in
one line, and resumes onto the store once it answers again; commands that
wait on a store hung from the start give one line in time, and end within
10 s of a SIGTERM."""

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from waiting import wait_until

from common import storage, wire
from deploy.rundir.layout import snapshot_name

GRACE_S = 5
URI = "s3://qfleet-own/run"


def qfleet(server, *args) -> subprocess.Popen:
    """`qfleet ARGS...` against the test's own server, its stderr kept to read."""
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=server.env,
    )


def stored_updates(uri: str) -> int | None:
    """The updates of the store's checkpoint, once its learner file and the replay snapshot are there too."""
    names = storage.listdir(uri)
    if "checkpoint/run.msgpack" not in names or snapshot_name(0) not in names:
        return None
    body = wire.decode(storage.read_bounded(storage.join(uri, "checkpoint/run.msgpack"), 1 << 20), "run_checkpoint")
    return body["updates"] if f"checkpoint/{body['learner_file']}" in names else None


def ended(proc: subprocess.Popen, timeout_s: float) -> tuple[int, list[str], float]:
    """(exit status, stderr's lines, seconds it took to end)."""
    started = time.monotonic()
    _, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, err.splitlines(), time.monotonic() - started


def outage_line(lines: list[str]) -> str:
    """The one line of the outage (beside a warning that a snapshot could not be written, a shard's own line)."""
    assert not any("Traceback" in line for line in lines), "\n".join(lines)
    (line,) = [s for s in lines if s.startswith("qfleet: ") and not s.startswith("qfleet: warning:")]
    return line


def kept_files(line: str) -> tuple[dict, bool]:
    """The local copy the line names: its summary.json, and whether its checkpoint is there (then removed)."""
    kept = Path(re.search(r"are kept in (\S+);", line).group(1))
    try:
        return json.loads((kept / "summary.json").read_text()), (kept / "checkpoint" / "run.msgpack").is_file()
    finally:
        shutil.rmtree(kept)


def _train_until_the_store_hangs(server) -> None:
    """A run onto the store, which hangs once a checkpoint and a replay snapshot are there: the run stops within
    its grace period, in one line that names the local copy of its checkpoint and summary."""
    train = qfleet(
        server,
        *("train", "--out", URI),
        *("--set", "run.target_return=1e9", "--set", "run.max_wall_s=120"),
        *("--set", "run.checkpoint_period_s=1", "--set", "run.snapshot_period_s=1"),
        *("--set", f"run.storage_grace_s={GRACE_S}"),
    )
    try:
        updates = wait_until(lambda: stored_updates(URI), 90, "a checkpoint and a replay snapshot in the store")
        server.hang()
        status, lines, took = ended(train, GRACE_S + 15 + 30)
    finally:
        server.go_on()
        if train.poll() is None:
            train.kill()
    assert status == 1 and took < GRACE_S + 15, (status, took, lines[-5:])
    line = outage_line(lines)
    assert line.startswith(f"qfleet: {URI}: the store did not answer for {GRACE_S} s, so the run stopped; ")
    assert f"once the store answers, `qfleet resume {URI}` goes on" in line
    summary, checkpoint_kept = kept_files(line)
    assert summary["status"] == "interrupted" and summary["learner_updates"] >= updates and checkpoint_kept


def test_a_store_hung_mid_run_stops_it_cleanly_and_the_run_resumes_onto_the_store(own_s3_server):
    _train_until_the_store_hangs(own_s3_server)
    # The store answers again: the run goes on from its checkpoint there, its
    # replay from the shard's snapshot there, under a new lease (this host's
    # last holder is gone). Then the store hangs again and a SIGTERM asks the
    # run to stop: it ends, its final files kept locally. (About 9 s here, nearly
    # all of it the job's own stop: its shard, blocked in a snapshot upload, keeps
    # the collector, the learner and the final checkpoint waiting their 3 s each.
    # What waits on the store after the job, the final upload, is the unit
    # test's: test_a_final_upload_waiting_on_a_hung_store_ends_soon_after_a_signal.)
    updates = stored_updates(URI)
    resume = qfleet(own_s3_server, "resume", URI)
    try:
        wait_until(lambda: (stored_updates(URI) or 0) > updates, 90, "the resumed run's own checkpoint")
        own_s3_server.hang()
        resume.send_signal(signal.SIGTERM)
        status, lines, took = ended(resume, 40)
    finally:
        own_s3_server.go_on()
        if resume.poll() is None:
            resume.kill()
    assert status == 1 and took < 15, (status, took, lines[-5:])
    # Its line: the store did not answer within the grace period, or for the seconds the command could still wait.
    line = outage_line(lines)
    assert re.match(rf"qfleet: ({URI}: the store did not answer|could not upload the run's last files to {URI})", line)
    summary, _ = kept_files(line)
    assert summary["status"] == "interrupted" and summary["resumed_at"]["updates"] == updates
    assert sum(s["restored_items"] for s in summary["shards"]) > 0  # the replay came back from the store


def test_commands_waiting_on_a_hung_store_give_one_line_in_time_and_end_on_sigterm(own_s3_server):
    storage.write_bytes(storage.join(URI, "config.json"), b"{}")  # a run to resume and evaluate
    own_s3_server.hang()
    started = time.monotonic()
    on_their_own = {  # each gives up at its deadline: train the run's grace period, the others a store call's
        "train": qfleet(
            own_s3_server, "train", "--out", "s3://qfleet-own/new", "--set", f"run.storage_grace_s={GRACE_S}"
        ),
        "eval": qfleet(own_s3_server, "eval", URI),
    }
    signalled = {
        "train": qfleet(own_s3_server, "train", "--out", "s3://qfleet-own/other"),
        "resume": qfleet(own_s3_server, "resume", URI),
        "eval": qfleet(own_s3_server, "eval", URI),
        "runs": qfleet(own_s3_server, "runs", "s3://qfleet-own"),
    }
    try:
        time.sleep(GRACE_S - 1)  # all of them waiting on the store by now
        for proc in signalled.values():
            proc.send_signal(signal.SIGTERM)
        for name, proc in signalled.items():
            status, lines, took = ended(proc, 30)
            assert status == 130 and took < 10, (name, status, took, lines)
            assert len(lines) == 1 and "stopped by SIGTERM while waiting for the store" in lines[0], (name, lines)
        status, lines, _ = ended(on_their_own["train"], 60)
        assert status == 2 and len(lines) == 1, lines
        assert lines == [f"qfleet: s3://qfleet-own/new: the store did not answer within {GRACE_S} s"], lines
        assert time.monotonic() - started < GRACE_S + 15
        status, lines, _ = ended(on_their_own["eval"], 60)
        assert status == 2 and lines == [f"qfleet: {URI}: the store did not answer within 30 s"], lines
        assert time.monotonic() - started < storage.CALL_TIMEOUT_S + 15
    finally:
        for proc in (*on_their_own.values(), *signalled.values()):
            if proc.poll() is None:
                proc.kill()
