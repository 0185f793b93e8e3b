# GDN grasp service on CPU. Build context: the repository root.
#
#   docker build -f docker/Dockerfile -t gdn-grasp-service .          # torch from the CPU index
#   docker build -f docker/Dockerfile --build-arg TORCH_SOURCE=wheels .   # torch from docker/wheels/
#   (the evaluator's image: docker/Dockerfile.eval)
#
# Stages: base (python + env) -> deps (venv: torch + the dependencies, from pyproject.toml
# only) and wheel (the project) -> service (the venv + the wheel installed). The torch wheels,
# pip's caches and the sources stay in the build stages; code edits rebuild only the small
# wheel and its layer, not the 1 GB of dependencies.

ARG PYTHON_IMAGE=python:3.11-slim

FROM ${PYTHON_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_DEFAULT_TIMEOUT=180 \
    LANG=C.UTF-8


FROM base AS deps
# Where torch comes from: a package index URL (default: PyTorch's CPU-only wheels; the default
# PyPI torch is a multi-GB CUDA build), or the word `wheels` for the wheel files put in
# docker/wheels/ (the test does this: `pip download torch==2.13.0 --no-deps -d docker/wheels`).
ARG TORCH_SOURCE=https://download.pytorch.org/whl/cpu
# Keep in step with the pin in pyproject.toml (extra `model`).
ARG TORCH_VERSION=2.13.0
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch's wheel only (README.md is there so the wildcard may match nothing): other wheels in the
# folder, e.g. the evaluator's, do not invalidate this layer
COPY docker/wheels/README.md docker/wheels/torch-* /tmp/wheels/
# torch alone first, without its dependencies: a cached layer that survives code changes; the
# project's install below resolves torch's own dependencies from the index. Then ~190 MB the
# service never uses go: C++ unit-test binaries and the headers for building extensions (eager
# CPU inference needs neither; torch_shm_manager stays).
RUN set -eu; \
    if [ "$TORCH_SOURCE" = wheels ]; then src="--no-index --find-links /tmp/wheels"; \
    else src="--index-url $TORCH_SOURCE"; fi; \
    pip install --no-deps $src "torch==${TORCH_VERSION}"; \
    t="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/torch"; \
    rm -rf "$t/test" "$t/include"; \
    find "$t/bin" -type f ! -name torch_shm_manager -delete
# The dependencies of `.[service]` from pyproject.toml alone (empty stand-ins for the packages),
# so that this layer, too, is rebuilt only when pyproject.toml changes, not with every edit.
COPY pyproject.toml README.md LICENSE /src/
RUN mkdir -p /src/model /src/service /src/evaluator \
 && touch /src/model/__init__.py /src/service/__init__.py /src/evaluator/__init__.py \
 && pip install --find-links /tmp/wheels "/src[service]" \
 && pip uninstall -y gdn-grasp \
 && rm -rf /src


FROM base AS wheel
# The project as a wheel; the shipped checkpoint is package data in it
# (pyproject: [tool.setuptools.package-data] model = ["checkpoints/**/*"]).
COPY pyproject.toml README.md LICENSE /src/
COPY model/ /src/model/
COPY service/ /src/service/
COPY evaluator/ /src/evaluator/
RUN pip wheel --no-deps --wheel-dir /dist /src


FROM base AS service
# An unprivileged user that owns nothing but its home; the venv stays root's, read-only to it.
RUN useradd --system --create-home --home-dir /home/gdn --uid 10001 --user-group \
        --shell /usr/sbin/nologin gdn
COPY --from=deps /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# `pip install .[service]`, as the project's wheel: --no-index proves the deps layer holds every
# dependency pyproject.toml asks for. Then a check that it imports and carries the checkpoint.
COPY --from=wheel /dist/ /tmp/dist/
RUN whl="$(ls /tmp/dist/gdn_grasp-*.whl)" \
 && pip install --no-index "${whl}[service]" \
 && rm -rf /tmp/dist \
 && cd / && python -c "import torch, service.app, model, pathlib; \
print('torch', torch.__version__, 'cuda', torch.version.cuda); \
d = pathlib.Path(model.__file__).parent / 'checkpoints' / 'default'; \
assert (d / 'model.safetensors').is_file(), f'no shipped checkpoint in {d}'; print('checkpoint', d)"
# Not the source folder: `python -m` puts the working directory on sys.path.
WORKDIR /home/gdn
# Settings are GDN_* environment variables (service/settings.py); these are the image's. The
# service binds 127.0.0.1 unless told otherwise; in a container it must listen on every interface.
ENV GDN_HOST=0.0.0.0 \
    GDN_PORT=8000
USER gdn
EXPOSE 8000
# Ready = checkpoint loaded and one warm-up pass done (OIP readiness path). No curl in the slim
# image: python's urllib does the probe. Podman keeps this only with --format docker.
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request as u; u.urlopen('http://127.0.0.1:%s/v2/health/ready' % os.environ.get('GDN_PORT', '8000'), timeout=4); sys.exit(0)"]
STOPSIGNAL SIGTERM
CMD ["python", "-m", "service"]
