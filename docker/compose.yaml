# planning-by-imagining: N replicas of the service behind nginx (docs/SCALE_OUT.md, "Service
# replicas"). From the repository root, with Docker Engine and the compose plugin (v2.20+):
#
#   docker compose -f docker/compose.yaml up --build --wait              # 2 replicas
#   docker compose -f docker/compose.yaml up -d --scale imagine=4 --wait  # any N
#   curl -s http://127.0.0.1:8000/readyz
#   curl -s -F bev=@service/samples/bev.png -F goal=30,0 http://127.0.0.1:8000/plan | head -c 300
#   docker compose -f docker/compose.yaml ps; docker compose -f docker/compose.yaml down
#
# The service is stateless (every request carries all its inputs; the models are read-only),
# so any replica answers any request and nginx needs no session affinity. Each replica is sized
# to 2 cores: 2 plan workers at 1 torch thread each and a short queue; a full replica answers
# 503 at once and nginx resends the request to another (docker/nginx.conf).
#
# Health: the image's own HEALTHCHECK polls /healthz (the process answers: liveness). Compose
# has one health status per container and uses it only for `depends_on` and `--wait`, so here
# it is readiness, /readyz (models loaded and warm): the balancer starts once every replica can
# plan, and `up --wait` returns then. Replicas added later by --scale join nginx's rotation
# when DNS lists them (10 s); until their models are loaded their 503 passes each request on.
name: imagine

services:
  imagine:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: imagine:cpu
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "2"
          memory: 2g
    # The IMAGINE_* settings (README "Operate"; ServiceSettings in service/settings.py). Keep
    # IMAGINE_WORKERS at the cores of `limits.cpus`, and IMAGINE_MAX_UPLOAD_MB and
    # IMAGINE_REQUEST_TIMEOUT_S consistent with nginx.conf (client_max_body_size,
    # proxy_read_timeout); tests/service/test_deploy.py checks both.
    environment:
      IMAGINE_HOST: "0.0.0.0"
      IMAGINE_PORT: "8000"
      IMAGINE_WORKERS: "2"
      IMAGINE_TORCH_THREADS: "1"
      IMAGINE_QUEUE: "4"
      IMAGINE_REQUEST_TIMEOUT_S: "10"
      IMAGINE_MAX_UPLOAD_MB: "20"
      IMAGINE_RETRY_AFTER_S: "1"
      IMAGINE_LOG_FORMAT: "json"
      IMAGINE_LOG_LEVEL: "info"
      IMAGINE_METRICS: "true"
    # Not published: only nginx reaches the replicas (on the project's network).
    expose:
      - "8000"
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 120s
      start_interval: 2s
    restart: unless-stopped
    # uvicorn finishes the requests in flight on SIGTERM (at most the 10 s deadline each).
    stop_grace_period: 30s

  lb:
    image: nginx:1.28
    depends_on:
      imagine:
        condition: service_healthy
    ports:
      - "${IMAGINE_LB_PORT:-8000}:8000"
    volumes:
      - ./nginx.conf:/etc/nginx/conf.d/default.conf:ro
    restart: unless-stopped
