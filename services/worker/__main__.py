"""`python -m services.worker`: the pipeline worker (services/launch.py, docker-compose.yml,
deploy/k8s)."""

from services.worker.runner import main

main()
