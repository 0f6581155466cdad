# A KubeRay RayJob for qfleet: KubeRay starts a RayCluster (the same shape as
# raycluster.yaml), submits the entrypoint with `ray job submit` from a
# submitter pod, and deletes the cluster when the job ends.
#   kubectl create secret generic ray-auth-token --from-file=auth_token=auth_token   # first
#   kubectl apply -f deploy/k8s/rayjob.yaml
#   kubectl logs -f job/qfleet-cartpole          # the submitter follows the job's logs
# Versions pinned to pyproject.toml: image qfleet:0.1.0-ray2.61.0 (deploy/cluster/Dockerfile),
# rayVersion 2.61.0. The token reaches every pod, the submitter's too, from the Secret;
# no Service is public (ClusterIP), and the dashboard listens on 127.0.0.1.
# --out must be a filesystem every pod mounts (a ReadWriteMany volume at
# /home/ray/runs) for replay snapshots; without one they are listed in
# summary.json's snapshot_errors and the job still runs.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: qfleet-cartpole
spec:
  entrypoint: qfleet train deploy/configs/cartpole.toml --set actors.num_collectors=8 --set replay.num_shards=2 --out /home/ray/runs/cartpole
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  submissionMode: K8sJobMode
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: qfleet:0.1.0-ray2.61.0
          env:
            - name: RAY_AUTH_MODE
              value: "token"
            - name: RAY_AUTH_TOKEN
              valueFrom:
                secretKeyRef: {name: ray-auth-token, key: auth_token}
  rayClusterSpec:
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
