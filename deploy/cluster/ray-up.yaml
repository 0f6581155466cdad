# qfleet on a cloud Ray cluster from Ray's cluster launcher (AWS here; the
# other providers differ only in `provider` and `node_config`):
#
#   pip install -e '.[cluster]'               # the same Ray as the cluster: 2.61.0
#   export RAY_AUTH_TOKEN_PATH=$HOME/.qfleet/auth_token   # a token for this cluster (README, "Running on a cluster")
#   ray up deploy/cluster/ray-up.yaml          # ships this token to the head, which ships it to every worker
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- python -m deploy.cli train \
#       --set actors.num_collectors=32 --set replay.num_shards=4 --out /home/ray/runs/big
#   (after `ray dashboard deploy/cluster/ray-up.yaml`, which forwards the dashboard over ssh)
#   ray down deploy/cluster/ray-up.yaml
#
# Versions pinned to pyproject.toml: Ray 2.61.0 (the images and the `cluster`
# extra), qfleet 0.1.0 (checked by the setup commands). The dashboard listens
# on the head's 127.0.0.1 only: nothing is exposed to the internet.
cluster_name: qfleet
auth_mode: token
max_workers: 33
upscaling_speed: 1.0
idle_timeout_minutes: 5

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

docker:
  image: rayproject/ray:2.61.0-py311-cpu
  container_name: ray_container
  pull_before_run: true
  run_options: ["--ulimit nofile=65536:65536"]

available_node_types:
  head:
    # The driver (and the learner, unless the GPU group is used) runs here.
    resources: {"head_node": 1}
    node_config:
      InstanceType: m5.xlarge
  cpu_workers:
    # Collectors and replay shards (placement.collector_resources = {collector_node = 1}
    # keeps collectors on these nodes); the autoscaler adds nodes for pending actors.
    min_workers: 2
    max_workers: 32
    resources: {"collector_node": 8}
    node_config:
      InstanceType: c5.2xlarge
  gpu_learner:
    # Optional: a learner on a GPU, with --set learner.device=cuda --set learner.num_gpus=1
    # --set 'placement.learner_resources={learner_node = 1}' --set placement.autoscaling=true
    # (the group starts at 0 nodes: the autoscaler adds one for the pending learner).
    min_workers: 0
    max_workers: 1
    resources: {"learner_node": 1}
    node_config:
      InstanceType: g5.xlarge
    docker:
      worker_image: rayproject/ray:2.61.0-py311-gpu

head_node_type: head

# This clone of qfleet, on every node at the same path.
file_mounts:
  /home/ray/qfleet: .
rsync_exclude: [".venv", "runs", "**/__pycache__"]

setup_commands:
  - pip install --quiet 'torch==2.13.0' && pip install --quiet -e '/home/ray/qfleet[cluster]'
  - >-
    python -c "import importlib.metadata as m, sys; v = (m.version('qfleet'), m.version('ray'));
    sys.exit(0 if v == ('0.1.0', '2.61.0') else f'qfleet {v[0]}, ray {v[1]}: expected 0.1.0, 2.61.0')"

head_start_ray_commands:
  - ray stop
  - >-
    RAY_max_direct_call_object_size=1048576 ray start --head --port=6379 --dashboard-host=127.0.0.1
    --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - RAY_max_direct_call_object_size=1048576 ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
