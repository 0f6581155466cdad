"""The real-cluster files: the cluster-launcher YAML passes Ray's own config
validation (as `ray up` runs it), the KubeRay manifests carry what KubeRay
needs, every node gets the token from one Secret, nothing is public, and
every version is the one pyproject.toml pins."""

import copy
import re
import shlex
import tomllib
from pathlib import Path

import jsonschema
import pytest
import ray
import yaml
from ray.autoscaler._private.util import prepare_config, validate_config

from deploy.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
QFLEET_VERSION = PYPROJECT["project"]["version"]
RAY_PIN = next(
    re.fullmatch(r"ray\[default\]==(\S+)", d).group(1)
    for d in PYPROJECT["project"]["optional-dependencies"]["cluster"]
    if d.startswith("ray[")
)
RAY_UP = ROOT / "deploy/cluster/ray-up.yaml"
K8S = {p.stem: yaml.safe_load(p.read_text()) for p in (ROOT / "deploy/k8s").glob("*.yaml")}


def test_the_pins_agree_with_the_base_dependency_and_the_installed_ray():
    assert RAY_PIN == ray.__version__  # the test environment runs the cluster's Ray
    base = next(d for d in PYPROJECT["project"]["dependencies"] if d.startswith("ray"))
    low, high = re.search(r">=([\d.]+),<([\d.]+)", base).groups()
    as_tuple = lambda v: tuple(int(x) for x in v.split("."))  # noqa: E731
    assert as_tuple(low) <= as_tuple(RAY_PIN) < as_tuple(high)


def ray_up_config() -> dict:
    return yaml.safe_load(RAY_UP.read_text())


def test_cluster_launcher_yaml_passes_rays_own_validation():
    config = ray_up_config()
    prepared = prepare_config(copy.deepcopy(config))  # what `ray up` does before validating
    validate_config(prepared)
    assert prepared["head_node_type"] == "head"
    types = prepared["available_node_types"]
    assert types["cpu_workers"]["max_workers"] > types["cpu_workers"]["min_workers"] >= 1  # autoscaling CPU group
    assert types["gpu_learner"]["min_workers"] == 0 and "-gpu" in types["gpu_learner"]["docker"]["worker_image"]
    assert config["auth_mode"] == "token"


@pytest.mark.parametrize(
    "breakage, message",
    [
        ("a key Ray does not know", "'not_a_key' was unexpected"),
        ("a node type key Ray does not know", "'min_replicas' was unexpected"),
        ("max_workers below the groups' min_workers", "max_workers` is smaller than the sum of `min_workers"),
    ],
)
def test_the_validator_would_catch_a_broken_launcher_yaml(breakage, message):
    config = ray_up_config()
    if breakage == "a key Ray does not know":
        config["not_a_key"] = 1
    elif breakage == "a node type key Ray does not know":
        config["available_node_types"]["cpu_workers"]["min_replicas"] = 2  # KubeRay's word, not the launcher's
    else:
        config["max_workers"] = 1
    with pytest.raises((jsonschema.ValidationError, ValueError), match=re.escape(message)):
        validate_config(prepare_config(config))


def test_cluster_launcher_yaml_pins_ray_and_qfleet():
    config = ray_up_config()
    images = [config["docker"]["image"], config["available_node_types"]["gpu_learner"]["docker"]["worker_image"]]
    assert all(re.fullmatch(rf"rayproject/ray:{re.escape(RAY_PIN)}-py311-(cpu|gpu)", i) for i in images), images
    setup = " ".join(config["setup_commands"])
    assert f"'{QFLEET_VERSION}', '{RAY_PIN}'" in setup and "qfleet[cluster]" in setup
    for cmd in config["head_start_ray_commands"]:
        assert "--dashboard-host=0.0.0.0" not in cmd
    assert "--dashboard-host=127.0.0.1" in " ".join(config["head_start_ray_commands"])


def cluster_specs():
    yield "raycluster", K8S["raycluster"]["spec"]
    yield "rayjob", K8S["rayjob"]["spec"]["rayClusterSpec"]


def containers(spec: dict) -> list[dict]:
    groups = [spec["headGroupSpec"], *spec["workerGroupSpecs"]]
    return [c for g in groups for c in g["template"]["spec"]["containers"]]


@pytest.mark.parametrize("name, spec", list(cluster_specs()))
def test_kuberay_cluster_specs_carry_what_kuberay_requires(name, spec):
    assert spec["rayVersion"] == RAY_PIN
    head = spec["headGroupSpec"]
    assert isinstance(head["rayStartParams"], dict) and head["template"]["spec"]["containers"]
    assert head.get("serviceType", "ClusterIP") == "ClusterIP"  # no public LoadBalancer
    assert head["rayStartParams"]["dashboard-host"] == "127.0.0.1"
    names = [g["groupName"] for g in spec["workerGroupSpecs"]]
    assert len(set(names)) == len(names) and {"cpu", "gpu-learner"} <= set(names)
    for g in spec["workerGroupSpecs"]:
        assert isinstance(g["rayStartParams"], dict)
        assert 0 <= g["minReplicas"] <= g["replicas"] <= g["maxReplicas"], g["groupName"]
        assert g["template"]["spec"]["containers"]
    gpu = next(g for g in spec["workerGroupSpecs"] if g["groupName"] == "gpu-learner")
    assert gpu["template"]["spec"]["containers"][0]["resources"]["limits"]["nvidia.com/gpu"] == "1"
    assert "learner_node" in gpu["rayStartParams"]["resources"]


@pytest.mark.parametrize("name, spec", list(cluster_specs()))
def test_every_pod_gets_the_token_from_the_secret_and_the_pinned_image(name, spec):
    pods = containers(spec)
    if name == "rayjob":
        pods += K8S["rayjob"]["spec"]["submitterPodTemplate"]["spec"]["containers"]
    for c in pods:
        env = {e["name"]: e for e in c["env"]}
        assert env["RAY_AUTH_MODE"]["value"] == "token", c["name"]
        assert env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"] == {"name": "ray-auth-token", "key": "auth_token"}
        assert re.fullmatch(rf"qfleet:{re.escape(QFLEET_VERSION)}-ray{re.escape(RAY_PIN)}(-gpu)?", c["image"]), c[
            "image"
        ]


def test_rayjob_runs_a_qfleet_command_that_parses():
    job = K8S["rayjob"]
    assert job["apiVersion"] == "ray.io/v1" and job["kind"] == "RayJob" and job["metadata"]["name"]
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[:2] == ["qfleet", "train"]
    args = build_parser().parse_args(argv[1:])
    assert args.out and (ROOT / args.config).exists()
    assert job["spec"]["shutdownAfterJobFinishes"] is True


def test_no_manifest_exposes_a_load_balancer():
    for name, doc in K8S.items():
        assert "LoadBalancer" not in yaml.safe_dump(doc), name


def test_the_dockerfile_builds_the_pinned_versions():
    text = (ROOT / "deploy/cluster/Dockerfile").read_text()
    assert f"FROM rayproject/ray:{RAY_PIN}-py311-" in text
    assert f"('{QFLEET_VERSION}', '{RAY_PIN}')" in text
