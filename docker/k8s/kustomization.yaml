# planning-by-imagining on Kubernetes (docs/SCALE_OUT.md, "Service replicas"). Build and push
# the image first (docker/Dockerfile), name it below (or `kustomize edit set image
# imagine=REGISTRY/imagine:TAG`), then:
#
#   kubectl apply -k docker/k8s
#   kubectl rollout status deployment/imagine
#   kubectl get hpa imagine --watch
#   kubectl port-forward service/imagine 8000:80 &
#   curl -s http://127.0.0.1:8000/readyz; curl -s http://127.0.0.1:8000/metrics | grep ^imagine_
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: imagine
    newName: imagine
    newTag: cpu
