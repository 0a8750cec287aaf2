# kubectl apply -k deploy/kubernetes/   (one shard: one Deployment + Service + HPA + its maps ConfigMap)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs: {app.kubernetes.io/part-of: mine-motion-prediction}
resources:
  - maps-configmap.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
