# The learner's update on one NVIDIA GPU (`--device cuda`; the image carries
# libtorch_cuda and the CUDA libraries PyPI's torch links). Needs the NVIDIA
# device plugin on the node. Actors stay on the CPU. Built, linked and tested
# on the CPU only: not yet measured on a GPU (README).
#   kubectl apply -k deploy/k8s/overlays/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target: {kind: StatefulSet, name: dialnav-learner}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --device
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: cuda
      - op: add
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
        value: 1
      - op: add
        path: /spec/template/spec/tolerations
        value:
          - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      # CUDA's kernel cache, on the writable /tmp (the root is read-only).
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value: {name: CUDA_CACHE_PATH, value: /tmp/cuda-cache}
