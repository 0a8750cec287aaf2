apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: mine-motion-prediction
  labels: {app.kubernetes.io/name: mine-motion-prediction}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: mine-motion-prediction}
