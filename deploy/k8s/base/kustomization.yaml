# The base: one learner (a StatefulSet of one with a volume for its run
# directory), its headless Service, the actors (a Job), the run config and
# the network policies. The namespace is not part of it (create it once;
# `kubectl delete -k` then leaves it, and the run's volume, alone):
#
#   kubectl create namespace dialnav
#   kubectl -n dialnav create secret generic dialnav-token --from-literal=token="$(openssl rand -hex 32)"
#   kubectl apply -k deploy/k8s/base        (or an overlay: ../overlays/gpu, ../overlays/monitoring)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dialnav
labels:
  - pairs: {app.kubernetes.io/part-of: dialnav}
    includeSelectors: false
resources:
  - config.yaml
  - learner.yaml
  - actors.yaml
  - networkpolicy.yaml
# One immutable tag per build (the git revision the Dockerfile labels), in
# the registry the cluster pulls from: `kustomize edit set image
# dialnav=REGISTRY/dialnav:TAG` in an overlay of your own.
images:
  - name: dialnav
    newName: registry.example.com/dialnav
    newTag: "0.1.0"
