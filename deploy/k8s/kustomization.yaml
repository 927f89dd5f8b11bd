# kubectl apply -k deploy/k8s applies the run; the Secrets come from kubectl create secret (deploy/README.md)
# and the scenes from scenes-job.yaml, which is left out here because a Job runs once.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
  - zenoh-configmap.yaml
  - storage.yaml
  - learner.yaml
  - relay.yaml
  - actors.yaml
# the one place to name the image in your registry; the manifests say usfnav:0.1.0
images:
  - name: usfnav
    newName: registry.example.org/usfnav
    newTag: 0.1.0
