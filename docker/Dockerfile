# planning-by-imagining: the HTTP service, CPU torch by default.
#
#   docker build -f docker/Dockerfile -t imagine:cpu .
#   docker run --rm -p 8000:8000 imagine:cpu
#
# GPU image (PyPI's torch==2.13.0 is the CUDA build, its CUDA libraries come as wheels; run with
# the NVIDIA container toolkit and tell the service to use it):
#
#   docker build -f docker/Dockerfile --build-arg TORCH_INDEX=https://pypi.org/simple -t imagine:gpu .
#   docker run --rm --gpus all -p 8000:8000 imagine:gpu imagine serve --host 0.0.0.0 --device cuda
#
# The install steps are those of .ci/run (which CI executes from scratch on every change, so
# CI proves them): Debian's libusb-1.0-0 for open3d, then `pip install -c constraints.txt -e .`
# in the source tree. The only addition is torch from the official CPU wheel index first (the
# PyPI torch wheel for Linux is the multi-GB CUDA build); the constraint torch==2.13.0 is then
# already satisfied by 2.13.0+cpu.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/home/imagine/.cache/numba \
    MPLCONFIGDIR=/home/imagine/.cache/matplotlib

# Same system package as .ci/run.
RUN apt-get update -qq \
    && apt-get install -y -qq --no-install-recommends libusb-1.0-0 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin imagine

WORKDIR /app
# The README's CPU step. Same version either way: constraints.txt pins torch==2.13.0.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install -q --index-url "${TORCH_INDEX}" torch==2.13.0

# Sources, shipped samples and the baked-in weights (weights/inpaint.pt and its model card).
COPY pyproject.toml constraints.txt README.md ./
COPY perception ./perception
COPY planning ./planning
COPY service ./service
COPY weights ./weights
# As in .ci/run (without the dev extras): an editable install, so the default weights path
# (weights/inpaint.pt beside the sources) is /app/weights/inpaint.pt.
RUN pip install -q -c constraints.txt -e .

USER imagine
# Compile the A* kernels into numba's cache now, not on the first request.
RUN python -c "from planning.astar import warmup; warmup()"

EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"
CMD ["imagine", "serve", "--host", "0.0.0.0", "--port", "8000"]
