# planning-by-imagining: the HTTP service, CPU torch by default.
#
#   docker build -f docker/Dockerfile -t imagine:cpu .
#   docker run --rm -p 8000:8000 imagine:cpu
#   docker run --rm -p 8000:8000 -e IMAGINE_WORKERS=2 -e IMAGINE_QUEUE=4 imagine:cpu
#
# Configuration: the container runs `imagine serve` with no flags, so it is configured by
# environment variables, IMAGINE_ + the setting in upper case (`imagine serve --help` names each
# one; a flag given after the image name still beats its variable). The ones that matter most:
#
#   IMAGINE_HOST=0.0.0.0        IMAGINE_PORT=8000      bind address and port (set below)
#   IMAGINE_WORKERS=1           IMAGINE_QUEUE=8        plans at once / waiting; more get 503
#   IMAGINE_TORCH_THREADS=1                            torch threads per plan (keep 1)
#   IMAGINE_WEIGHTS=/weights/inpaint.pt                another inpainting checkpoint (must load)
#   IMAGINE_SEG_WEIGHTS=...     IMAGINE_SEGMENTER=false     segmenter checkpoint / none at all
#   IMAGINE_WEIGHTS_DIR=/weights                       a folder replacing the baked-in weights/
#   IMAGINE_DEVICE=cuda         IMAGINE_STEREO=psmnet  IMAGINE_PSMNET=/weights/psmnet.tar
#   IMAGINE_MAX_UPLOAD_MB=20    IMAGINE_REQUEST_TIMEOUT_S=10    IMAGINE_MAX_STEREO_MPX=4
#   IMAGINE_MAX_PARSING=...     (default workers + queue + 2)
#   IMAGINE_LOG_FORMAT=json     IMAGINE_LOG_LEVEL=info one JSON object per log line (set below)
#   IMAGINE_ACCESS_LOG=true     IMAGINE_METRICS=true   access line per request; /metrics
#
# Replicas: docker/compose.yaml (N replicas behind nginx, docker/nginx.conf) and docker/k8s/
# (ConfigMap, Deployment, Service, HorizontalPodAutoscaler: `kubectl apply -k docker/k8s`).
#
# GPU image (PyPI's torch==2.13.0 is the CUDA build, its CUDA libraries come as wheels; run with
# the NVIDIA container toolkit and tell the service to use it):
#
#   docker build -f docker/Dockerfile --build-arg TORCH_INDEX=https://pypi.org/simple -t imagine:gpu .
#   docker run --rm --gpus all -p 8000:8000 -e IMAGINE_DEVICE=cuda imagine:gpu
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
    MPLCONFIGDIR=/home/imagine/.cache/matplotlib \
    IMAGINE_HOST=0.0.0.0 \
    IMAGINE_PORT=8000 \
    IMAGINE_LOG_FORMAT=json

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
COPY pyproject.toml setup.py constraints.txt README.md ./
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
    CMD python -c "import os, sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('IMAGINE_PORT', '8000'), timeout=4).status == 200 else 1)"
# Configured by the IMAGINE_* environment (above); /metrics serves Prometheus metrics.
CMD ["imagine", "serve"]
