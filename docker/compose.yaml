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
name: gdn

services:
  service:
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
