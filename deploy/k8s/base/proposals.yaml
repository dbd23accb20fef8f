# proposals: masklet proposals per view (classical or SAM2: model-backed, see overlays/gpu).
# Deployment + Service + HorizontalPodAutoscaler; probes and port checked by tests/services/test_deploy.py.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: proposals
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: proposals
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: toolsight
      app.kubernetes.io/component: proposals
  template:
    metadata:
      labels:
        app.kubernetes.io/name: toolsight
        app.kubernetes.io/component: proposals
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: proposals
          image: toolsight:0.1.0
          command: ["uvicorn", "services.proposals.app:app", "--host", "0.0.0.0", "--port", "8002"]
          ports:
            - name: http
              containerPort: 8002
          envFrom:
            - configMapRef:
                name: toolsight-env
          env:
            - name: TOOLSIGHT_PORT
              value: "8002"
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
  name: proposals
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: proposals
spec:
  selector:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: proposals
  ports:
    - name: http
      port: 8002
      targetPort: http
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: proposals
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: proposals
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: proposals
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
