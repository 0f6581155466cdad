"""Ray's workers start with the job's worker environment (deploy/job/ray/ray_session.py WORKER_ENV)."""

import os

import ray

from deploy.job.ray.allocator import ALLOCATOR_ENV
from deploy.job.ray.ray_session import WORKER_ENV


@ray.remote(num_cpus=0)
def environment_of_a_worker() -> dict:
    return dict(os.environ)


def test_workers_get_one_blas_thread_and_the_allocator_settings(ray_local):
    env = ray.get(environment_of_a_worker.remote())
    # Each setting reached the worker (a value the user had already set wins: setdefault).
    for name, value in WORKER_ENV.items():
        assert env.get(name) == os.environ.get(name, value), name
    for name, value in ALLOCATOR_ENV.items():
        assert env.get(name) == os.environ.get(name, value), name
    assert env.get("OMP_NUM_THREADS") == os.environ.get("OMP_NUM_THREADS", "1")
