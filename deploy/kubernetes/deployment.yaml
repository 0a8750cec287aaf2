# The prediction service: stateless replicas behind the Service; every replica loads the model baked in
# the image and the maps of the mmp-maps ConfigMap. Threads and CPU go together: onnxruntime does not
# read the container's CPU limit, so MMP_ORT_INTRA_OP_THREADS (+ the event loop and MMP_PREPARE_THREADS
# workers, which mostly wait on it) is sized to the 2-CPU request = limit (Guaranteed QoS, no throttling).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mine-motion-prediction
  labels: {app.kubernetes.io/name: mine-motion-prediction, app.kubernetes.io/component: inference}
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels: {app.kubernetes.io/name: mine-motion-prediction}
  strategy:
    type: RollingUpdate
    # a new replica must get ready (model loaded, warmed up) before an old one goes: a bad model or map
    # in a rollout never takes capacity away (the new pod exits 2 and the rollout stalls)
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: mine-motion-prediction, app.kubernetes.io/component: inference}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # drain (MMP_DRAIN_DELAY_S: readiness 503 while endpoints update) + finish in-flight
      # (MMP_GRACEFUL_TIMEOUT_S) must fit in the grace period, with a margin, before SIGKILL
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: mine-motion-prediction}
      containers:
        - name: service
          image: mine-motion-prediction:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          env:
            - {name: MMP_HOST, value: "0.0.0.0"}
            - {name: MMP_PORT, value: "8000"}
            - {name: MMP_MAPS_DIR, value: /app/maps}
            - {name: MMP_ORT_INTRA_OP_THREADS, value: "2"}
            - {name: MMP_PREPARE_THREADS, value: "2"}
            - {name: MMP_MAX_QUEUE_AGENTS, value: "1024"}
            - {name: MMP_DRAIN_DELAY_S, value: "5"}
            - {name: MMP_GRACEFUL_TIMEOUT_S, value: "20"}
            # transport limits: with them a replica's memory stays far inside its limit whatever clients send
            # (reports/reliability.md, "Hostile transport")
            - {name: MMP_MAX_HEADER_BYTES, value: "16384"}
            - {name: MMP_HEADER_TIMEOUT_S, value: "10"}
            - {name: MMP_BODY_TIMEOUT_S, value: "20"}
            - {name: MMP_MAX_CONNECTIONS, value: "512"}
            - {name: MMP_MAX_INFLIGHT_BODY_BYTES, value: "67108864"}
            - {name: MMP_LOG_LEVEL, value: info}
            - name: MMP_API_TOKEN
              valueFrom:
                secretKeyRef: {name: mine-motion-prediction-token, key: token, optional: true}
          resources:
            requests: {cpu: "2", memory: 768Mi}
            limits: {cpu: "2", memory: 1536Mi}
          # the port opens only after the model and every map loaded (else the process exits 2)
          startupProbe:
            httpGet: {path: /health/live, port: http}
            periodSeconds: 2
            failureThreshold: 60
            timeoutSeconds: 2
          livenessProbe:
            httpGet: {path: /health/live, port: http}
            periodSeconds: 10
            failureThreshold: 3
            timeoutSeconds: 3
          readinessProbe:
            httpGet: {path: /health/ready, port: http}
            periodSeconds: 2
            failureThreshold: 1
            successThreshold: 1
            timeoutSeconds: 2
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: maps, mountPath: /app/maps, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: maps
          configMap: {name: mine-motion-prediction-maps}
        - name: tmp
          emptyDir: {sizeLimit: 64Mi}
