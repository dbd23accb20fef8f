# Puts the model-backed stages (proposals: SAM2; coarse-pose: FoundationPose) on GPU nodes:
#   kubectl apply -k deploy/k8s/overlays/gpu
# Needs the NVIDIA device plugin (nvidia.com/gpu resource) and, for those two stages, the GPU
# image toolsight:0.1.0-gpu (onnxruntime-gpu; set by gpu-stage.yaml), built with
#   docker build -f deploy/Dockerfile --build-arg ONNX_EXTRA=onnx-gpu -t toolsight:0.1.0-gpu .
# The other processes keep the CPU image toolsight:0.1.0. backends.yaml switches the default
# backends to SAM2 / FoundationPose. Adjust the node label and taint to your cluster's.
# Your registry: `images: [{name: toolsight, newName: registry.example.org/toolsight}]` keeps
# both tags (a newTag would give every pod the same image).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: backends.yaml
  - path: gpu-stage.yaml
    target:
      kind: Deployment
      name: proposals
  - path: gpu-stage.yaml
    target:
      kind: Deployment
      name: coarse-pose
