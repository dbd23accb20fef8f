# JSON 6902 patch applied to each model-backed stage Deployment (see kustomization.yaml).
# The GPU image: deploy/Dockerfile built with --build-arg ONNX_EXTRA=onnx-gpu (onnxruntime-gpu
# instead of onnxruntime), tagged <version>-gpu.
- op: replace
  path: /spec/template/spec/containers/0/image
  value: toolsight:0.1.0-gpu
- op: add
  path: /spec/template/spec/nodeSelector
  value:
    nvidia.com/gpu.present: "true"
- op: add
  path: /spec/template/spec/tolerations
  value:
    - key: nvidia.com/gpu
      operator: Exists
      effect: NoSchedule
- op: add
  path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
  value: 1
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    # EGL rendering on the GPU needs the "graphics" capability from the NVIDIA container toolkit
    name: NVIDIA_DRIVER_CAPABILITIES
    value: compute,utility,graphics
