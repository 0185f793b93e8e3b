# GDN grasp service, CPU. From this folder (docker/):
#
#   docker compose up                      # build, start, serve on http://127.0.0.1:8000
#   docker compose --profile eval up       # ... and run the evaluator against it
#
# The same with Podman: see README.md here (podman-setup.sh, then podman-compose).
#
# Knobs (environment or an .env file next to this one):
#   GDN_HOST_PORT      host port to publish (default 8000)
#   GDN_TORCH_SOURCE   where the image build takes torch: an index URL (default: PyTorch's CPU
#                      wheels) or `wheels` for the files in docker/wheels/
#   GDN_TORCH_THREADS, GDN_MAX_CONCURRENT, GDN_LOG_LEVEL: service settings (service/settings.py)
#   GDN_API_KEYS       comma-separated bearer tokens; when set, /detect* and /metrics need one
#   GDN_QUEUE_SIZE     requests that may wait for an inference slot before a 503 (default 8)
#
# N replicas behind a load balancer (HAProxy, docker/Dockerfile.lb and haproxy.cfg), instead of
# the one `service`:
#   docker compose --profile replicas up lb        # GDN_REPLICAS (default 2), on GDN_LB_PORT (8080)
name: gdn

services:
  service: &service
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        TORCH_SOURCE: ${GDN_TORCH_SOURCE:-https://download.pytorch.org/whl/cpu}
    image: localhost/gdn-grasp-service:latest
    ports:
      - "${GDN_HOST_PORT:-8000}:8000"
    environment:
      # The shipped checkpoint (model/checkpoints/default, installed in the image) is the
      # default; mount another and set GDN_CHECKPOINT to serve it instead.
      # inside the container: every interface (the published port decides who reaches it)
      GDN_HOST: 0.0.0.0
      GDN_API_KEYS: ${GDN_API_KEYS:-}
      GDN_TORCH_THREADS: ${GDN_TORCH_THREADS:-1}
      GDN_MAX_CONCURRENT: ${GDN_MAX_CONCURRENT:-1}
      GDN_LOG_LEVEL: ${GDN_LOG_LEVEL:-info}
      GDN_QUEUE_SIZE: ${GDN_QUEUE_SIZE:-8}
    healthcheck:
      # readiness: checkpoint loaded and warm-up pass done
      test:
        - CMD
        - python
        - -c
        - "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/v2/health/ready', timeout=4)"
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 120s
    # the service drains in-flight requests for up to GDN_SHUTDOWN_TIMEOUT_S (30 s) on SIGTERM
    stop_grace_period: 35s
    restart: unless-stopped

  # `service` as GDN_REPLICAS replicas that publish no port: the load balancer reaches them by
  # the name `replica` (one DNS record per container) and checks each on /v2/health/ready.
  replica:
    <<: *service
    profiles: ["replicas"]
    ports: []
    deploy:
      mode: replicated # (podman-compose reads replicas only with it)
      replicas: ${GDN_REPLICAS:-2}

  lb:
    profiles: ["replicas"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.lb
    image: localhost/gdn-grasp-lb:latest
    ports:
      - "${GDN_LB_PORT:-8080}:8000"
    depends_on:
      - replica
    restart: unless-stopped

  eval:
    profiles: ["eval"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.eval
    image: localhost/gdn-grasp-eval:latest
    depends_on:
      service:
        condition: service_healthy
    # The evaluator also waits for readiness itself (Podman < 4.6 ignores service_healthy).
    # Another task or a quick run: docker compose --profile eval run --rm eval \
    #   single --url http://service:8000 --trials 10 --out /home/gdn/results --wait-ready 300
    command: ["all", "--url", "http://service:8000", "--out", "/home/gdn/results", "--wait-ready", "300"]
    volumes:
      - eval-results:/home/gdn/results

volumes:
  eval-results:
