# kubectl apply -k deploy/k8s   (after creating the token secret, see deploy/README.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dialnav
resources:
  - namespace.yaml
  - config.yaml
  - learner.yaml
  - actors.yaml
images:
  - name: dialnav
    newName: dialnav
    newTag: latest
