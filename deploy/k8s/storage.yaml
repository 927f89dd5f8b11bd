# Scenes are written once (scenes-job.yaml, or copied in) and then read by the learner and every actor, on
# any node. ReadOnlyMany is what the pods need; writing the volume once needs storage that also mounts it
# read-write (NFS or hostPath volumes do; CSI drivers mount a ReadOnlyMany claim read-only, so there ask for
# ReadWriteMany instead: the pods mount it readOnly anyway).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: usfnav-scenes
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests:
      storage: 10Gi
---
# Only the learner writes a run folder (checkpoints, summary, dashboard recording): one node at a time.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: usfnav-runs
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 20Gi
