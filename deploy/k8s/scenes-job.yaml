# Fills the scenes volume once: the thesis preset's four rooms, rendered headless with MuJoCo (EGL, Mesa's
# software rasterizer). Not in kustomization.yaml: a Job runs once, and re-applying a finished one fails.
#   kubectl apply -f deploy/k8s/scenes-job.yaml && kubectl -n usfnav wait --for=condition=complete job/usfnav-scenes --timeout=1h
# The generator is deterministic (same seed, identical files), so a rerun rewrites the same scenes.
apiVersion: batch/v1
kind: Job
metadata:
  name: usfnav-scenes
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: scenes
spec:
  backoffLimit: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: usfnav
        app.kubernetes.io/component: scenes
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # makes the freshly provisioned volume writable for the non-root user
        fsGroup: 10001
      containers:
        - name: scenes
          image: usfnav:0.1.0
          imagePullPolicy: IfNotPresent
          args: [scenes, build, --preset, thesis, --out, /data/scenes, --jobs, "4"]
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: scenes
              mountPath: /data/scenes
      volumes:
        # mounted read-write here only: the learner and actors mount it readOnly
        - name: scenes
          persistentVolumeClaim:
            claimName: usfnav-scenes
