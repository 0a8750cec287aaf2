# Scale on CPU (inference is CPU-bound): at 70 % of the 2-CPU request a replica is near its saturation
# throughput; shedding (mmp_shed_requests_total) before that means the queue limit is too low.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mine-motion-prediction
  labels: {app.kubernetes.io/name: mine-motion-prediction}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: mine-motion-prediction}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies: [{type: Pods, value: 2, periodSeconds: 30}]
    scaleDown:
      stabilizationWindowSeconds: 300
      policies: [{type: Pods, value: 1, periodSeconds: 60}]
