# The service's pods. No `replicas:` here: the HorizontalPodAutoscaler (hpa.yaml) owns the
# count, and `kubectl apply` then never resets it. Every pod answers any request (stateless).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: imagine
  labels:
    app.kubernetes.io/name: imagine
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: imagine
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod must be ready (its models loaded) before an old one goes.
      maxSurge: 1
      maxUnavailable: 0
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
        seccompProfile:
          type: RuntimeDefault
      # preStop (5 s) + the requests in flight (at most the 10 s deadline each) + margin.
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
          # 2 cores = IMAGINE_WORKERS (configmap.yaml). Requests equal to limits: the pod is
          # never throttled below what its workers need, and the HPA's utilisation is a share
          # of these 2 cores.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          # /healthz answers as soon as the process runs; /readyz once the models are loaded
          # and warm (503 until then). The startup probe waits up to 2 minutes for the weights
          # to load (a few seconds normally) before liveness counts; a checkpoint that fails to
          # load keeps /readyz at 503 and the pod restarts, in view.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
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
          lifecycle:
            # Endpoints drop a terminating pod asynchronously: keep serving a few seconds so
            # no request is sent to a closed port during a scale-down or a rollout.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
