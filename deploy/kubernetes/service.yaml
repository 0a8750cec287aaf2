apiVersion: v1
kind: Service
metadata:
  name: mine-motion-prediction
  labels: {app.kubernetes.io/name: mine-motion-prediction}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: mine-motion-prediction}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
