"""qfleet.Run reads a run on disk and the same run in an object store (moto's S3 on 127.0.0.1) alike."""

import shutil
from pathlib import Path

import numpy as np
import pytest

import qfleet

RUN = Path(__file__).resolve().parents[1] / "data" / "run-d6ed1af"  # a grid world run: 12-vectors, 4 actions


def test_a_run_in_a_store_reads_as_the_same_run_on_disk_and_its_copy_goes_with_close(bucket):
    import fsspec

    fs = fsspec.filesystem("s3", skip_instance_cache=True)
    uri = f"{bucket}/runs/grid"
    fs.put(str(RUN) + "/", uri, recursive=True)
    here = qfleet.Run(RUN)
    with qfleet.Run(uri) as there:
        assert there.location == uri and there.path.is_dir() and there.path != RUN
        assert there.config == here.config and there.summary == here.summary and there.summary["status"]
        assert there.metrics() == here.metrics() and len(here.metrics()) > 1
        obs = np.eye(12, dtype=np.float32)
        assert np.array_equal(there.policy().q_values(obs), here.policy().q_values(obs))
        assert there.policy().version == here.policy().version == 1520
        copy = there.path
    assert not copy.exists()  # the local copy is removed with the Run


def test_a_run_without_metrics_says_so_in_one_line(tmp_path):
    shutil.copytree(RUN, tmp_path / "run")
    (tmp_path / "run" / "metrics.jsonl").unlink()
    with pytest.raises(qfleet.RefusedInput, match=r"run: no metrics\.jsonl \(not a run directory\?\)"):
        qfleet.Run(tmp_path / "run").metrics()
    with pytest.raises(qfleet.RefusedInput, match="holds no run"):
        qfleet.Run("s3://qfleet-no-such-bucket-here/x")
