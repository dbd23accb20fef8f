# gateway: public API (/v1): validates frame sets, stores frames in Redis, queues jobs.
# Deployment + Service + HorizontalPodAutoscaler; probes and port checked by tests/services/test_deploy.py.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gateway
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: gateway
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: toolsight
      app.kubernetes.io/component: gateway
  template:
    metadata:
      labels:
        app.kubernetes.io/name: toolsight
        app.kubernetes.io/component: gateway
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: gateway
          image: toolsight:0.1.0
          command: ["uvicorn", "services.gateway.app:app", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: toolsight-env
          env:
            - name: TOOLSIGHT_PORT
              value: "8000"
            - name: TOOLSIGHT_API_KEYS_FILE
              value: /etc/toolsight/auth/api_keys
            - name: TOOLSIGHT_REQUIRE_AUTH
              value: "true"
          resources:
            requests:
              cpu: "250m"
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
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
            - name: auth
              mountPath: /etc/toolsight/auth
              readOnly: true
      volumes:
        - name: model-store
          persistentVolumeClaim:
            claimName: toolsight-model-store
        - name: models
          persistentVolumeClaim:
            claimName: toolsight-models
            readOnly: true
        - name: auth
          secret:
            secretName: toolsight-auth
            items:
              - key: api_keys
                path: api_keys
---
apiVersion: v1
kind: Service
metadata:
  name: gateway
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: gateway
spec:
  selector:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: gateway
  ports:
    - name: http
      port: 8000
      targetPort: http
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: gateway
  labels:
    app.kubernetes.io/name: toolsight
    app.kubernetes.io/component: gateway
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: gateway
  minReplicas: 2
  maxReplicas: 6
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
