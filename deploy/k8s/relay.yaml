# The relays: one per node (a DaemonSet), each a Zenoh router between the learner and the actors of its node
# (usfnav relay). The learner then sends each weights broadcast once per node, not once per actor pod.
#
# Actors dial tls/usfnav-relay:7448. The Service keeps that traffic on the actor's own node
# (internalTrafficPolicy: Local), so each actor reaches the relay beside it, and every relay shares one
# certificate that names the Service:
#   usfnav secure add-relay pki usfnav-relay --host usfnav-relay,usfnav-relay.usfnav.svc.cluster.local
apiVersion: v1
kind: Service
metadata:
  name: usfnav-relay
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: relay
spec:
  selector:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: relay
  # only the relay on the connecting pod's node: never a hop to another node, which the relay is there to save
  internalTrafficPolicy: Local
  ports:
    - name: zenoh
      port: 7448
      targetPort: zenoh
      protocol: TCP
---
apiVersion: apps/v1
kind: DaemonSet
metadata:
  name: usfnav-relay
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
    app.kubernetes.io/component: relay
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: usfnav
      app.kubernetes.io/component: relay
  template:
    metadata:
      labels:
        app.kubernetes.io/name: usfnav
        app.kubernetes.io/component: relay
    spec:
      # the relay never talks to the Kubernetes API; no token in the pod, nothing to steal
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # makes the projected key readable through its group
        fsGroup: 10001
      containers:
        - name: relay
          image: usfnav:0.1.0
          imagePullPolicy: IfNotPresent
          # run-agnostic: every run of the learner goes through it, and it reconnects when the learner moves
          args:
            - relay
            - --secure
            - /etc/usfnav/relay
            - --connect
            - tls/usfnav-learner:7447
            - --listen
            - tls/0.0.0.0:7448
          ports:
            - name: zenoh
              containerPort: 7448
              protocol: TCP
          # it copies messages, it does not compute: a core carries a node's weights and updates
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: identity
              mountPath: /etc/usfnav/relay
              readOnly: true
      volumes:
        # one folder as secure add-relay writes it (ca.pem, cert.pem, key.pem, zenoh.json5): the json5 names
        # the other three relative to itself
        - name: identity
          projected:
            # owner and group read only; fsGroup makes the group the relay's
            defaultMode: 0440
            sources:
              - secret:
                  name: usfnav-relay-tls
                  items:
                    - {key: ca.pem, path: ca.pem}
                    - {key: cert.pem, path: cert.pem}
                    - {key: key.pem, path: key.pem}
              - configMap:
                  name: usfnav-zenoh
                  items:
                    - {key: relay.json5, path: zenoh.json5}
