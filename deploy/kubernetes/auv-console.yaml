# The console on Kubernetes: replicas behind a Service and an Ingress (ingress-nginx).
#
#   kubectl create secret generic auv-console --from-literal=token=$(python3 -c \
#       "import secrets; print(secrets.token_urlsafe(16))")
#   kubectl apply -f deploy/kubernetes/auv-console.yaml
#   # participants open https://console.example.org/?token=THE-TOKEN
#
# One replica = one core = --max-sessions 8 (docs/workshop.md, "Capacity"); set
# `replicas` to ceil(participants / 8) (40 -> 5, 100 -> 13, 400 -> 50) and push the
# image built from the repository's Dockerfile to your registry first.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: auv-console
  labels: {app: auv-console}
spec:
  replicas: 3
  selector:
    matchLabels: {app: auv-console}
  template:
    metadata:
      labels: {app: auv-console}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: console
          image: auv-console:latest  # your registry's copy of the image
          args: ["auv-console", "--host", "0.0.0.0", "--port", "8080", "--workers", "1",
                 "--max-sessions", "8"]
          env:
            - name: AUV_CONSOLE_TOKEN
              valueFrom:
                secretKeyRef: {name: auv-console, key: token}
          ports:
            - {name: http, containerPort: 8080}
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {cpu: "1", memory: 1Gi}
          startupProbe:  # a worker imports the simulator and viser: allow it a minute
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
---
apiVersion: v1
kind: Service
metadata:
  name: auv-console
spec:
  selector: {app: auv-console}
  ports:
    - {name: http, port: 80, targetPort: http}
---
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: auv-console
  annotations:
    # ingress-nginx proxies websockets by itself; keep quiet ones open for a lesson
    nginx.ingress.kubernetes.io/proxy-read-timeout: "14400"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "14400"
    nginx.ingress.kubernetes.io/proxy-buffering: "off"
    # the fewest-pending balancer of ingress-nginx (it has no least_conn)
    nginx.ingress.kubernetes.io/load-balance: "ewma"
spec:
  ingressClassName: nginx
  rules:
    - host: console.example.org
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service: {name: auv-console, port: {name: http}}
