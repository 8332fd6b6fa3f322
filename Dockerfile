# The serving image: onnxruntime + FastAPI, no torch, and only the code serving needs (the service,
# the kneecast/ command and shared modules, the client library and gait, which replay reads
# recordings with): no training/, export/ or loadtest/, so `kneecast --help` lists what works here.
# setup.py installs the packages present. Build from the repository root:
#   docker build -t kneecast . && docker run -p 8000:8000 kneecast
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# serving-install:begin  tests/system/test_service_install.py replays exactly these steps in a fresh venv.
# The dependencies come from the lock (`make lock` writes it from pyproject.toml), hashes checked; the
# package itself adds none.
COPY deploy/requirements.lock deploy/
RUN python -m pip install --no-cache-dir --no-compile --require-hashes -r deploy/requirements.lock
COPY pyproject.toml setup.py README.md ./
COPY kneecast/ kneecast/
COPY gait/ gait/
COPY service/ service/
COPY clients/ clients/
RUN python -m pip install --no-cache-dir --no-compile --no-deps . && python -m pip check
# serving-install:end

COPY models/ models/
RUN useradd --create-home --uid 10001 kneecast
USER kneecast

EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready', timeout=2).status != 200)"]
# `make serve`'s command, listening on all interfaces inside the container.
CMD ["kneecast", "serve", "--host", "0.0.0.0", "--port", "8000"]
