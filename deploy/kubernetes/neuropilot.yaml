# neuropilot on Kubernetes: replicas behind a headless Service for client-side balancing, the
# weights directory on a volume every replica shares, TLS and a bearer token from Secrets.
#
#   kubectl create secret tls neuropilot-tls --cert=server.pem --key=server.key
#   kubectl create secret generic neuropilot-token --from-file=token=./token
#   kubectl apply -f deploy/kubernetes/neuropilot.yaml
#
# Clients resolve the headless Service's DNS name (one address per ready pod) and keep each
# session on the replica that created it (docs/deploy.md). Where TLS ends at the cluster's own
# proxy instead, drop the tls volume and the --tls-* arguments and add --allow-plaintext-token:
# the token then travels in clear between the proxy and the pods.
apiVersion: v1
kind: ConfigMap
metadata:
  name: neuropilot-config
data:
  serve.toml: |
    [runtime]
    # SIGTERM: Controller health goes NOT_SERVING at once, streams get this long to end;
    # terminationGracePeriodSeconds below covers it
    shutdown_grace_ms = 20000
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: neuropilot-weights
spec:
  # every replica reads the weights the others save
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: neuropilot
  labels:
    app: neuropilot
spec:
  replicas: 2
  selector:
    matchLabels:
      app: neuropilot
  template:
    metadata:
      labels:
        app: neuropilot
    spec:
      # shutdown_grace_ms (20 s) plus the time to save a running Learn and stop
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: neuropilot
          image: neuropilot:latest
          imagePullPolicy: IfNotPresent
          args:
            - serve
            - --listen
            - 0.0.0.0:50051
            - --config
            - /etc/neuropilot/serve.toml
            - --weights
            - /var/lib/neuropilot/weights
            - --tls-cert
            - /etc/neuropilot/tls/tls.crt
            - --tls-key
            - /etc/neuropilot/tls/tls.key
            - --auth-token-file
            - /etc/neuropilot/token/token
          ports:
            - name: grpc
              containerPort: 50051
          # the probes use Kubernetes' built-in gRPC health checks (grpc.health.v1, never behind
          # the token): readiness asks for the Controller, which goes NOT_SERVING on SIGTERM so the
          # pod leaves the rotation while it drains; liveness asks for the empty service name,
          # which stays SERVING while the server drains
          readinessProbe:
            grpc:
              port: 50051
              service: neuropilot.v1.Controller
            periodSeconds: 2
            failureThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              memory: 6Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
          volumeMounts:
            - name: config
              mountPath: /etc/neuropilot/serve.toml
              subPath: serve.toml
              readOnly: true
            - name: weights
              mountPath: /var/lib/neuropilot/weights
            - name: tls
              mountPath: /etc/neuropilot/tls
              readOnly: true
            - name: token
              mountPath: /etc/neuropilot/token
              readOnly: true
            # iceoryx2 and temporary files
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: neuropilot-config
        - name: weights
          persistentVolumeClaim:
            claimName: neuropilot-weights
        - name: tls
          secret:
            secretName: neuropilot-tls
        - name: token
          secret:
            secretName: neuropilot-token
        - name: tmp
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: neuropilot
spec:
  # headless: the DNS name resolves to every ready pod, for client-side balancing
  clusterIP: None
  selector:
    app: neuropilot
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
