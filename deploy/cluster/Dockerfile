# The image deploy/k8s/ runs: Ray 2.61.0 on Python 3.11 with qfleet 0.1.0 installed.
#   docker build -f deploy/cluster/Dockerfile -t qfleet:0.1.0-ray2.61.0 .            # CPU
#   docker build -f deploy/cluster/Dockerfile --build-arg VARIANT=gpu -t qfleet:0.1.0-ray2.61.0-gpu .
# Both versions are pinned to pyproject.toml (tests/unit/test_manifests.py checks it).
ARG VARIANT=cpu
FROM rayproject/ray:2.61.0-py311-${VARIANT}
COPY --chown=ray:users . /home/ray/qfleet
RUN pip install --no-cache-dir 'torch==2.13.0' \
 && pip install --no-cache-dir '/home/ray/qfleet[cluster]' \
 && python -c "import importlib.metadata as m; assert (m.version('qfleet'), m.version('ray')) == ('0.1.0', '2.61.0')"
WORKDIR /home/ray/qfleet
