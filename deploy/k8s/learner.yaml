# The learner: one Zenoh router per run, reached by the relays (relay.yaml) as tls/usfnav-learner:7447. Its
# certificate must name this Service (usfnav secure init pki --learner-host
# usfnav-learner,usfnav-learner.usfnav.svc.cluster.local), since the relays keep Zenoh's name check on.
apiVersion: v1
kind: Service
metadata:
  name: usfnav-learner
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: learner
spec:
  selector:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: learner
  # no dashboard port: with a tls/ endpoint the learner binds the rerun server to its pod's loopback, which
  # only kubectl port-forward reaches
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: usfnav-learner
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: learner
spec:
  # exactly one learner per run folder
  replicas: 1
  # never two learners on one run folder during a rollout: the old one stops (and checkpoints) first
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: usfnav
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: usfnav
        app.kubernetes.io/component: learner
    spec:
      # the learner never talks to the Kubernetes API; no token in the pod, nothing to steal
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # makes the runs volume writable, and the projected key readable through its group
        fsGroup: 10001
      # SIGTERM makes the learner write its checkpoint and summary before it exits
      terminationGracePeriodSeconds: 120
      containers:
        - name: learner
          image: usfnav:0.1.0
          imagePullPolicy: IfNotPresent
          # resume when the run folder holds a checkpoint: a pod moved to another node continues the run
          # instead of starting it over on top of the old one ($$ is Kubernetes' escape for a literal $( )
          command: [sh, -c]
          args:
            - >-
              exec usfnav learner --secure /etc/usfnav/learner --listen tls/0.0.0.0:7447
              --agent zhu --scenes /data/scenes --out /runs/zhu --minutes 600
              $$(test -f /runs/zhu/checkpoint.pt && echo --resume)
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          # no TCP readiness probe: a bare connect to a TLS listener only adds a failed handshake to the log
          # every period, and actors retry until the learner listens anyway
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: identity
              mountPath: /etc/usfnav/learner
              readOnly: true
            - name: scenes
              mountPath: /data/scenes
              readOnly: true
            - name: runs
              mountPath: /runs
      volumes:
        # one folder as secure init writes it (ca.pem, cert.pem, key.pem, zenoh.json5): the json5 names the
        # other three relative to itself
        - name: identity
          projected:
            # owner and group read only; fsGroup makes the group the learner's
            defaultMode: 0440
            sources:
              - secret:
                  name: usfnav-learner-tls
                  items:
                    - {key: ca.pem, path: ca.pem}
                    - {key: cert.pem, path: cert.pem}
                    - {key: key.pem, path: key.pem}
              # what `usfnav secure revoke` wrote (pki/learner/revoked.crl.pem), once there is one: the kubelet
              # refreshes the file in place, and the learner re-reads it within seconds of a change
              - secret:
                  name: usfnav-revocations
                  optional: true
                  items:
                    - {key: revoked.crl.pem, path: revoked.crl.pem}
              - configMap:
                  name: usfnav-zenoh
                  items:
                    - {key: learner.json5, path: zenoh.json5}
        - name: scenes
          persistentVolumeClaim:
            claimName: usfnav-scenes
            readOnly: true
        - name: runs
          persistentVolumeClaim:
            claimName: usfnav-runs
