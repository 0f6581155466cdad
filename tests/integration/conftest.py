"""One embedded Ray (2 CPUs) for the whole integration session, always shut down."""

import pytest


@pytest.fixture(scope="session")
def ray_local():
    from deploy.job.ray_session import ray_session

    with ray_session(None):
        yield
