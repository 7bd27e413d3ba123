# Voluntary disruptions (node drains, cluster upgrades) leave at least one pod serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: imagine
  labels:
    app.kubernetes.io/name: imagine
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: imagine
