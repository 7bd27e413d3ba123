# The IMAGINE_* settings of every replica (README "Operate"; ServiceSettings in
# service/settings.py). Change them, then `kubectl rollout restart deployment/imagine`.
# Each replica gets 2 cores (deployment.yaml): 2 plan workers at 1 torch thread each and a
# short queue; a full replica answers 503 with Retry-After at once, so scale with replicas
# (the HorizontalPodAutoscaler, hpa.yaml) rather than with a longer queue.
apiVersion: v1
kind: ConfigMap
metadata:
  name: imagine-config
  labels:
    app.kubernetes.io/name: imagine
data:
  IMAGINE_HOST: "0.0.0.0"
  IMAGINE_PORT: "8000"
  IMAGINE_WORKERS: "2"
  IMAGINE_TORCH_THREADS: "1"
  IMAGINE_QUEUE: "4"
  IMAGINE_REQUEST_TIMEOUT_S: "10"
  IMAGINE_MAX_UPLOAD_MB: "20"
  IMAGINE_LOG_FORMAT: "json"
  IMAGINE_LOG_LEVEL: "info"
  IMAGINE_METRICS: "true"
  # Other weights from a volume (mount it in deployment.yaml): the checkpoint must then load.
  # IMAGINE_WEIGHTS: "/weights/inpaint.pt"
  # IMAGINE_WEIGHTS_DIR: "/weights"
