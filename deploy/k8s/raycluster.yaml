# A KubeRay RayCluster for qfleet: one head, a scalable group of CPU workers.
# The image must contain qfleet (pip install . of this repository).
# Token authentication: create the secret first (see README, "Running on a Ray cluster"):
#   ray get-auth-token --generate
#   kubectl create secret generic ray-auth-token --from-file=auth_token=$HOME/.ray/auth_token
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: qfleet
spec:
  rayVersion: "2.61.0"
  headGroupSpec:
    rayStartParams:
      dashboard-host: "127.0.0.1"   # not exposed; use kubectl port-forward if needed
      num-cpus: "0"                 # the head schedules nothing but the driver
    template:
      spec:
        containers:
          - name: ray-head
            image: qfleet:latest
            env:
              - name: RAY_AUTH_MODE
                value: "token"
              - name: RAY_AUTH_TOKEN
                valueFrom:
                  secretKeyRef: {name: ray-auth-token, key: auth_token}
              # Chunks of actors.chunk_size transitions travel inline in the
              # call, not through the object store (deploy/launch.py).
              - name: RAY_max_direct_call_object_size
                value: "1048576"
            resources:
              limits: {cpu: "2", memory: 4Gi}
  workerGroupSpecs:
    - groupName: cpu
      replicas: 4
      minReplicas: 1
      maxReplicas: 32
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: qfleet:latest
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
