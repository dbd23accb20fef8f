# coarse_pose: multi-view coarse pose (classical or FoundationPose: model-backed, see overlays/gpu).
# Deployment + Service + HorizontalPodAutoscaler; probes and port checked by tests/services/test_deploy.py.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coarse-pose
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: coarse-pose
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: toolsight
      app.kubernetes.io/component: coarse-pose
  template:
    metadata:
      labels:
        app.kubernetes.io/name: toolsight
        app.kubernetes.io/component: coarse-pose
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: coarse-pose
          image: toolsight:0.1.0
          command: ["uvicorn", "services.coarse_pose.app:app", "--host", "0.0.0.0", "--port", "8004"]
          ports:
            - name: http
              containerPort: 8004
          envFrom:
            - configMapRef:
                name: toolsight-env
          env:
            - name: TOOLSIGHT_PORT
              value: "8004"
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
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 36
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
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
apiVersion: v1
kind: Service
metadata:
  name: coarse-pose
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: coarse-pose
spec:
  selector:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: coarse-pose
  ports:
    - name: http
      port: 8004
      targetPort: http
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: coarse-pose
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: coarse-pose
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: coarse-pose
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
