"""deploy/local-cluster.sh as a user runs it: a head and two worker nodes
(`ray start`), the default job submitted with `ray job submit`, CartPole-v1
solved, then Ctrl-C mid-job: the job writes an interrupted summary, the
script prints its digest, and no process the cluster started is left."""

import glob
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SOLVED = re.compile(r"eval\s+(\d+(?:\.\d+)?)")


def marked_processes(state: str) -> list[int]:
    """Processes whose environment carries the script's marker for this cluster."""
    found = []
    for path in glob.glob("/proc/[0-9]*/environ"):
        try:
            if f"QFLEET_LOCAL_CLUSTER={state}".encode() in Path(path).read_bytes():
                found.append(int(path.split("/")[2]))
        except OSError:
            pass
    return found


def as_a_terminal_would_start_it() -> None:
    """SIGINT back to its default in the script's process: a pytest started in
    the background (`make test &`, a CI runner) passes SIGINT on ignored, and
    bash cannot trap a signal it was started with ignored: the Ctrl-C would be lost."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_local_cluster_solves_cartpole_and_ctrl_c_leaves_nothing(tmp_path):
    out = tmp_path / "run"
    log_path = tmp_path / "script.log"
    with open(log_path, "w") as log:
        # Its own session, as a terminal's foreground job: Ctrl-C goes to its whole group.
        script = subprocess.Popen(
            # The job must still run at the Ctrl-C: neither the default 2M-step budget (a minute at 30k steps/s)
            # nor the target may end it first.
            [
                "bash",
                "deploy/local-cluster.sh",
                "--set",
                "run.stop_on_target=false",
                "--set",
                "run.max_wall_s=120",
                "--set",
                "run.max_env_steps=100000000",
                "--out",
                str(out),
            ],
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=as_a_terminal_would_start_it,
        )
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and script.poll() is None:
            text = log_path.read_text()
            if any(float(v) >= 475 for v in SOLVED.findall(text)):
                break
            time.sleep(0.5)
        text = log_path.read_text()
        assert script.poll() is None, f"the script ended before the job solved:\n{text[-3000:]}"
        state = re.search(r"state in (\S+)", text).group(1)
        assert len(re.findall(r"^local-cluster: node 127\.0\.0\.\d", text, flags=re.M)) == 3, text[-3000:]
        assert "submitting qfleet-" in text and "Running entrypoint for job qfleet-" in text  # through ray job submit
        assert marked_processes(state), "the cluster's processes should carry the marker"
        os.killpg(script.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        assert script.wait(timeout=90) == 130
    finally:
        if script.poll() is None:
            os.killpg(script.pid, signal.SIGKILL)
    text = log_path.read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solved"] is True and summary["status"] == "interrupted"
    assert "local-cluster: CartPole-v1: interrupted, solved in" in text  # the script's digest of it, one paragraph
    assert summary["placement"]["mode"] == "spread" and len(summary["placement"]["nodes"]) == 3
    assert summary["learner"]["host"] == "actor" and summary["collectors"][0]["node_ip"].startswith("127.0.0.")
    assert "each qfleet actor's own process" in summary["memory_counted"]
    assert "no process it started is left" in text
    assert marked_processes(state) == []
    assert not Path(state).exists()  # the token and Ray's files went with the cluster
