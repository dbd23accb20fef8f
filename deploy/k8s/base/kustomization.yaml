# CPU-only stack: kubectl apply -k deploy/k8s/base
# First create the auth Secret the pods read (they do not start without it): API keys for the
# gateway (`<scopes>:<key>` per line, scopes estimate / admin / admin+estimate, keys >= 16 chars)
# and the internal token the pipeline worker sends to the stages:
#   kubectl create namespace toolsight
#   kubectl -n toolsight create secret generic toolsight-auth \
#     --from-file=api_keys=keys.txt --from-literal=internal_token="$(openssl rand -hex 32)"
# GPU nodes for the model-backed stages: kubectl apply -k deploy/k8s/overlays/gpu
# Images are pinned: toolsight:<pyproject version> (deploy/Dockerfile), redis:7.4.2-alpine.
# The HorizontalPodAutoscalers own the replica counts: their Deployments set no spec.replicas
# (a re-apply would reset the scale).
# Your registry: add
#   images:
#     - name: toolsight
#       newName: registry.example.org/toolsight
#       newTag: "0.1.0"
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: toolsight
resources:
  - namespace.yaml
  - configmap.yaml
  - storage.yaml
  - redis.yaml
  - gateway.yaml
  - templates.yaml
  - proposals.yaml
  - association.yaml
  - coarse-pose.yaml
  - refinement.yaml
  - worker.yaml
  - templates-worker.yaml
