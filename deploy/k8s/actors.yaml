# The actors: a StatefulSet, so that each pod has a stable name (usfnav-actor-0..N-1) and with it its own
# certificate, whose CN is that name. Scale with kubectl scale statefulset/usfnav-actor --replicas=N, after
# the Secret holds certificates for every ordinal below N.
#
# Actors dial the relay on their own node (relay.yaml), which links them to the learner.
#
# Kubernetes requires a governing Service for a StatefulSet. Headless, and with no ports: nothing connects
# to an actor; actors only dial their relay.
apiVersion: v1
kind: Service
metadata:
  name: usfnav-actor
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: actor
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: actor
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: usfnav-actor
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: actor
spec:
  serviceName: usfnav-actor
  replicas: 4
  # actors are independent: start and stop them all at once, not one ordinal after another
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: usfnav
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: usfnav
        app.kubernetes.io/component: actor
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # lets the init container read the Secret's keys through their group
        fsGroup: 10001
      # the pod template is the same for every pod, but the certificate must not be: the init container
      # picks this pod's files out of the Secret that holds every actor's, so the actor itself never sees
      # another actor's key
      initContainers:
        - name: identity
          image: usfnav:0.1.0
          imagePullPolicy: IfNotPresent
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          command: [sh, -c]
          args:
            - |
              set -eu
              all=/etc/usfnav/actors
              own=/etc/usfnav/identity
              if [ ! -f "$all/$POD_NAME.cert.pem" ] || [ ! -f "$all/$POD_NAME.key.pem" ]; then
                echo "no certificate for $POD_NAME in Secret usfnav-actors-tls: run usfnav secure add-actor pki $POD_NAME and update the Secret" >&2
                exit 1
              fi
              cp "$all/ca.pem" "$own/ca.pem"
              cp "$all/$POD_NAME.cert.pem" "$own/cert.pem"
              cp /etc/usfnav/zenoh/actor.json5 "$own/zenoh.json5"
              (umask 077 && cat "$all/$POD_NAME.key.pem" > "$own/key.pem")
              chmod 600 "$own/key.pem"
          # the one-line message above then shows in kubectl describe pod, not only in the init log
          terminationMessagePolicy: FallbackToLogsOnError
          resources:
            requests:
              cpu: 10m
              memory: 16Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: all-actors
              mountPath: /etc/usfnav/actors
              readOnly: true
            - name: zenoh
              mountPath: /etc/usfnav/zenoh
              readOnly: true
            - name: identity
              mountPath: /etc/usfnav/identity
      containers:
        - name: actor
          image: usfnav:0.1.0
          imagePullPolicy: IfNotPresent
          # with --secure the actor's name is its certificate's CN, which is the pod's name; it reaches the
          # learner through its node's relay
          args:
            - actor
            - --secure
            - /etc/usfnav/identity
            - --connect
            - tls/usfnav-relay:7448
            - --scenes
            - /data/scenes
            - --envs
            - "16"
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: identity
              mountPath: /etc/usfnav/identity
              readOnly: true
            - name: scenes
              mountPath: /data/scenes
              readOnly: true
      volumes:
        # every actor's certificate and key, as flat keys (ca.pem, usfnav-actor-0.cert.pem, ...): mounted
        # only into the init container
        - name: all-actors
          secret:
            secretName: usfnav-actors-tls
            defaultMode: 0440
        - name: zenoh
          configMap:
            name: usfnav-zenoh
            items:
              - {key: actor.json5, path: actor.json5}
        # this pod's identity, in memory: the key never touches a node's disk
        - name: identity
          emptyDir:
            medium: Memory
            sizeLimit: 1Mi
        - name: scenes
          persistentVolumeClaim:
            claimName: usfnav-scenes
            readOnly: true
