# A KubeRay RayCluster for qfleet: one head, a scalable group of CPU workers,
# and an optional GPU group for the learner (replicas: 0; set 1 to use it).
# The image is deploy/cluster/Dockerfile's, tagged with the versions of
# pyproject.toml (qfleet 0.1.0, Ray 2.61.0):
#   docker build -f deploy/cluster/Dockerfile -t qfleet:0.1.0-ray2.61.0 .
# Token authentication: every pod gets RAY_AUTH_TOKEN from one Secret, made first
# (README, "Running on a cluster"):
#   python -c 'import secrets; print(secrets.token_hex(32))' > auth_token
#   kubectl create secret generic ray-auth-token --from-file=auth_token=auth_token
# Nothing is exposed outside the cluster: the head's Service is a ClusterIP and
# the dashboard listens on 127.0.0.1 (kubectl port-forward to reach it).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: qfleet
spec:
  rayVersion: "2.61.0"
  headGroupSpec:
    serviceType: ClusterIP
    rayStartParams:
      dashboard-host: "127.0.0.1"   # not exposed; use kubectl port-forward if needed
      num-cpus: "0"                 # the head schedules nothing but the driver
      resources: '"{\"head_node\": 1}"'
    template:
      spec:
        containers:
          - name: ray-head
            image: qfleet:0.1.0-ray2.61.0
            env:
              - name: RAY_AUTH_MODE
                value: "token"
              - name: RAY_AUTH_TOKEN
                valueFrom:
                  secretKeyRef: {name: ray-auth-token, key: auth_token}
              # Chunks of actors.chunk_size transitions travel inline in the
              # call, not through the object store (deploy/job/ray/launch.py).
              - name: RAY_max_direct_call_object_size
                value: "1048576"
            resources:
              limits: {cpu: "2", memory: 4Gi}
  workerGroupSpecs:
    - groupName: cpu
      replicas: 4
      minReplicas: 1
      maxReplicas: 32
      rayStartParams:
        resources: '"{\"collector_node\": 8}"'
      template:
        spec:
          containers:
            - name: ray-worker
              image: qfleet:0.1.0-ray2.61.0
              env:
                - name: RAY_AUTH_MODE
                  value: "token"
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef: {name: ray-auth-token, key: auth_token}
                - name: RAY_max_direct_call_object_size
                  value: "1048576"
              resources:
                limits: {cpu: "8", memory: 16Gi}
    # The learner on a GPU: replicas 1, and --set learner.device=cuda --set learner.num_gpus=1
    # --set 'placement.learner_resources={learner_node = 1}'.
    - groupName: gpu-learner
      replicas: 0
      minReplicas: 0
      maxReplicas: 1
      rayStartParams:
        resources: '"{\"learner_node\": 1}"'
      template:
        spec:
          containers:
            - name: ray-worker
              image: qfleet:0.1.0-ray2.61.0-gpu
              env:
                - name: RAY_AUTH_MODE
                  value: "token"
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef: {name: ray-auth-token, key: auth_token}
                - name: RAY_max_direct_call_object_size
                  value: "1048576"
              resources:
                limits: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
