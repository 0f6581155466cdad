"""Ray's workers start with the job's worker environment (deploy/launch.py WORKER_ENV)."""

import os

import ray

from deploy.launch import WORKER_ENV


@ray.remote(num_cpus=0)
def environment_of_a_worker() -> dict:
    return dict(os.environ)


def test_workers_get_one_blas_thread_and_the_allocator_settings(ray_local):
    env = ray.get(environment_of_a_worker.remote())
    assert {k: env.get(k) for k in WORKER_ENV} == WORKER_ENV
    assert "MALLOC_MMAP_THRESHOLD_" in WORKER_ENV and "OMP_NUM_THREADS" in WORKER_ENV
