# planning-by-imagining on Kubernetes: a ConfigMap (the IMAGINE_* settings), a Deployment and a
# Service. Build and push the image first (docker/Dockerfile), set `image:` below, then:
#
#   kubectl apply -f docker/k8s.yaml
#   kubectl rollout status deployment/imagine
#   kubectl port-forward service/imagine 8000:80 &
#   curl -s http://127.0.0.1:8000/readyz; curl -s http://127.0.0.1:8000/metrics | grep ^imagine_
#
# Settings are environment variables (README "Operate"): change the ConfigMap and restart the
# pods (`kubectl rollout restart deployment/imagine`). Each replica gets 2 cores: 2 plan workers
# at 1 torch thread each, a short queue; a full replica answers 503 with Retry-After at once,
# so scale with `replicas` (the service is stateless) rather than with a longer queue.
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
  # Other weights from a volume (mount it below): the checkpoint must then load.
  # IMAGINE_WEIGHTS: "/weights/inpaint.pt"
  # IMAGINE_WEIGHTS_DIR: "/weights"
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: imagine
  labels:
    app.kubernetes.io/name: imagine
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: imagine
  template:
    metadata:
      labels:
        app.kubernetes.io/name: imagine
      annotations:
        # For a Prometheus that discovers pods by these annotations (the common
        # kubernetes-pods scrape job); the Prometheus Operator uses a PodMonitor instead.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: "/metrics"
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: imagine
          image: imagine:cpu
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef:
                name: imagine-config
          ports:
            - name: http
              containerPort: 8000
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          # /healthz answers as soon as the process runs; /readyz only once the models are
          # loaded and warm (503 until then), so traffic reaches ready pods only.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          securityContext:
            allowPrivilegeEscalation: false
---
apiVersion: v1
kind: Service
metadata:
  name: imagine
  labels:
    app.kubernetes.io/name: imagine
spec:
  selector:
    app.kubernetes.io/name: imagine
  ports:
    - name: http
      port: 80
      targetPort: http
