"""deploy/job/ray/allocator.py: the glibc settings apply here, and the env form says the same."""

import platform

from deploy.job.ray.allocator import ALLOCATOR_ENV, MMAP_THRESHOLD_BYTES, TRIM_THRESHOLD_BYTES, tune_allocator


def test_tune_allocator_applies_where_the_c_library_is_glibc():
    on_glibc = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
    assert tune_allocator() is on_glibc


def test_the_environment_form_carries_the_same_thresholds():
    assert int(ALLOCATOR_ENV["MALLOC_MMAP_THRESHOLD_"]) == MMAP_THRESHOLD_BYTES
    assert int(ALLOCATOR_ENV["MALLOC_TRIM_THRESHOLD_"]) == TRIM_THRESHOLD_BYTES
    # The mmap threshold must stay under glibc's maximum (32 MiB on 64-bit) or glibc ignores it.
    assert 0 < MMAP_THRESHOLD_BYTES <= 32 << 20
