# One stable address for all ready pods (port 80 -> the pods' "http" port). No session
# affinity: any pod answers any request.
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
