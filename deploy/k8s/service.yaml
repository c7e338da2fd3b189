# One stable address for all replicas: http://llgd/grasp inside the cluster. Any replica
# can answer any request (they are stateless), so no session affinity.
apiVersion: v1
kind: Service
metadata:
  name: llgd
  labels:
    app.kubernetes.io/name: llgd
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: llgd
  ports:
    - name: http
      port: 80
      targetPort: http
