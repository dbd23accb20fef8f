# templates worker: consumes the registration stream, renders and caches templates.
# No HTTP: no Service and no HTTP probes (Kubernetes restarts it when the process exits).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: templates-worker
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: templates-worker
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: toolsight
      app.kubernetes.io/component: templates-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: toolsight
        app.kubernetes.io/component: templates-worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: templates-worker
          image: toolsight:0.1.0
          command: ["python", "-m", "services.templates.worker"]
          envFrom:
            - configMapRef:
                name: toolsight-env
          env:
            - name: TOOLSIGHT_INTERNAL_TOKEN  # stages accept only calls carrying it
              valueFrom:
                secretKeyRef:
                  name: toolsight-auth
                  key: internal_token
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          volumeMounts:
            - name: model-store
              mountPath: /data/model_store
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: model-store
          persistentVolumeClaim:
            claimName: toolsight-model-store
        - name: models
          persistentVolumeClaim:
            claimName: toolsight-models
            readOnly: true
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: templates-worker
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: templates-worker
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: templates-worker
  minReplicas: 1
  maxReplicas: 2
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
