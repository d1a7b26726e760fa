# The RCI cluster on Kubernetes, as Kustomize (built into kubectl: `kubectl apply -k
# deploy/k8s`). Plain manifests plus one image override: nothing to template, so no Helm.
# See deploy/k8s/README.md for what changes from the compose cluster.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: rci
labels:
  - pairs:
      app.kubernetes.io/part-of: rci
    includeSelectors: false
resources:
  - namespace.yaml
  - storage.yaml
  - coordinator.yaml
  - redistributor.yaml
  - learner.yaml
  - actors.yaml
# The image every container runs; point it at your registry:
#   kustomize edit set image rci=registry.example.com/rci:0.1.0
images:
  - name: rci
    newName: rci
    newTag: local
