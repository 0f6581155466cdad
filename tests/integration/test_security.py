"""Nobody without the token gets in: Ray's token authentication stays on."""

import os
import subprocess
import sys

import ray

from deploy.job.ray_session import InsecureRayError, ray_session

CONNECT = """
import sys, ray
try:
    ray.init(address=sys.argv[1], logging_level="ERROR")
except Exception as e:
    print("REFUSED", type(e).__name__, e)
    sys.exit(3)
print("CONNECTED", ray.cluster_resources())
"""


def test_a_client_without_the_token_is_refused(ray_local, tmp_path):
    gcs = ray.get_runtime_context().gcs_address
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(HOME=str(tmp_path), RAY_AUTH_MODE="disabled")  # no token file, auth off on its side
    proc = subprocess.run([sys.executable, "-c", CONNECT, gcs], env=env, capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert "CONNECTED" not in out, out
    assert proc.returncode != 0
    assert "Authentication token is missing or incorrect" in out, out


def test_qfleet_refuses_to_start_ray_without_authentication(monkeypatch):
    if ray.is_initialized():  # ray_session reuses a running Ray; this check is for a fresh start
        monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    try:
        with ray_session(None):
            raise AssertionError("started Ray with authentication disabled")
    except InsecureRayError as e:
        assert "RAY_AUTH_MODE=disabled" in str(e)
