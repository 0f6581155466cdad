"""What integration tests share, each made once a session and always stopped: one
embedded Ray (2 CPUs), one MLflow tracking server (test_tracking.py, test_tune.py)."""

import pytest


@pytest.fixture(scope="session")
def ray_local():
    from deploy.job.ray.ray_session import ray_session

    with ray_session(None):
        yield


@pytest.fixture(scope="session")
def mlflow_server(tmp_path_factory):
    """A real `mlflow server` on 127.0.0.1 (SQLite, a local artifact root): its start is about 15 s, once."""
    from tracking_servers import MlflowServer

    server = MlflowServer(tmp_path_factory.mktemp("mlflow"))
    yield server
    server.stop()
