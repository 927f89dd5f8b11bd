# The learner's certificate names usfnav-learner.usfnav.svc.cluster.local: another namespace needs another
# --learner-host at secure init (and a new namespace here and in kustomization.yaml).
apiVersion: v1
kind: Namespace
metadata:
  name: usfnav
  labels:
    app.kubernetes.io/name: usfnav
