"""The reaper's last net: a dead driver's Ray processes found by the session
directory they keep their logs open in, however few of them it saw alive."""

import subprocess
import sys
import time

import psutil

from deploy.job.process.session import _ray_session_processes


def _holding_open(path) -> subprocess.Popen:
    """A process that keeps `path` open until killed, as a Ray process keeps its log."""
    path.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", f"f = open({str(path)!r}, 'w'); import time; time.sleep(60)"])
    deadline = time.monotonic() + 20
    while not any(f.path == str(path) for f in psutil.Process(proc.pid).open_files()):
        assert time.monotonic() < deadline, "the helper never opened its file"
        time.sleep(0.05)
    return proc


def test_the_processes_of_the_dead_drivers_session_are_found_and_no_others(tmp_path):
    dead_driver_pid = 4_000_123
    ours = _holding_open(tmp_path / f"session_2026-12-21_20-46-34_505929_{dead_driver_pid}" / "logs" / "raylet.out")
    other = _holding_open(tmp_path / "session_2026-12-21_20-46-34_505929_4000124" / "logs" / "raylet.out")
    try:
        info = {"driver_pid": dead_driver_pid, "driver_create_time": time.time() - 60, "processes": []}
        assert [p.pid for p in _ray_session_processes(info)] == [ours.pid]
        # A process older than the driver is not its Ray's, whatever it holds open (a reused pid).
        assert _ray_session_processes({**info, "driver_create_time": time.time() + 60}) == []
        assert _ray_session_processes({"processes": []}) == []
    finally:
        for proc in (ours, other):
            proc.kill()
            proc.wait()


def test_the_reaper_removes_only_a_private_ray_directory_of_this_user(tmp_path, monkeypatch):
    import os
    import tempfile

    from deploy.job.process.session import RAY_DIR_PREFIX, remove_left_ray_dir

    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))
    left = tmp_path / f"{RAY_DIR_PREFIX}abcd1234"
    (left / "ray" / "session_2026-12-24_11-00-00_1_4321").mkdir(parents=True)
    left.chmod(0o700)
    assert not remove_left_ray_dir(str(left), driver_pid=999)  # another driver's Ray
    assert remove_left_ray_dir(str(left), driver_pid=4321) and not left.exists()

    elsewhere = tmp_path / "sub" / f"{RAY_DIR_PREFIX}abcd1234"  # not directly in a temp dir
    elsewhere.mkdir(parents=True, mode=0o700)
    named_else = tmp_path / "important"  # not qfleet's name
    named_else.mkdir(mode=0o700)
    shared = tmp_path / f"{RAY_DIR_PREFIX}shared00"  # not 0700: not one qfleet made
    shared.mkdir()
    shared.chmod(0o755)
    target = tmp_path / "target"
    target.mkdir(mode=0o700)
    link = tmp_path / f"{RAY_DIR_PREFIX}linked00"
    link.symlink_to(target)
    for d in (elsewhere, named_else, shared, target):  # each holds that driver's Ray session: refused for its place
        (d / "ray" / "session_2026-12-24_11-00-00_1_4321").mkdir(parents=True)
    for path in (elsewhere, named_else, shared, link, None, 42):
        assert not remove_left_ray_dir(path if path is None or isinstance(path, int) else str(path), 4321)
    assert all(p.exists() for p in (elsewhere, named_else, shared, target)) and os.path.islink(link)
