# The grasp service on Kubernetes: a Deployment of N replicas of the service image (docker/Dockerfile)
# behind a Service, with the image's probes: /v2/health/live (the process answers) and
# /v2/health/ready (checkpoint loaded and warm; 503 while not, so a replica gets traffic only once
# ready). Schema-checked by tests/test_docker_manifests.py (kubernetes-validate, offline); not run on
# a cluster by the tests.
#
#   kubectl apply -f docker/kubernetes.yaml
#   kubectl port-forward service/gdn-grasp 8000:8000
#
# Push the image where the cluster pulls from and set `image:` below. Scale with
# `kubectl scale deployment/gdn-grasp --replicas N`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gdn-grasp
  labels:
    app.kubernetes.io/name: gdn-grasp
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: gdn-grasp
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0 # a new replica is ready before an old one goes
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gdn-grasp
    spec:
      # the service drains in-flight requests for up to GDN_SHUTDOWN_TIMEOUT_S (30 s) on SIGTERM
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001 # the image's user gdn
        runAsGroup: 10001
      containers:
        - name: service
          image: localhost/gdn-grasp-service:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: GDN_HOST
              value: "0.0.0.0"
            - name: GDN_TORCH_THREADS
              value: "1" # one per CPU requested below
            - name: GDN_MAX_CONCURRENT
              value: "1"
            # - name: GDN_API_KEYS          # bearer tokens for /detect* and /metrics (from a Secret)
            #   valueFrom: {secretKeyRef: {name: gdn-grasp, key: api-keys}}
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 2Gi
          # checkpoint load + warm-up: up to 5 minutes before liveness counts
          startupProbe:
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 5
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /v2/health/ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 2
          lifecycle:
            # SIGTERM only after the endpoints have dropped this pod, so no new request reaches a
            # replica that is closing its socket
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
---
apiVersion: v1
kind: Service
metadata:
  name: gdn-grasp
  labels:
    app.kubernetes.io/name: gdn-grasp
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: gdn-grasp
  ports:
    - name: http
      port: 8000
      targetPort: http
