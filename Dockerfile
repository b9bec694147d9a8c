# The serving image: the service (runtime + postprocess + service at run time), the OpenVINO
# backend (about 180 MB; `--backend auto` serves on it where it agrees with onnxruntime) and
# the compiled preprocessing kernels (numba, about 210 MB), no torch. Every package folder is
# copied because the one distribution installs them all; without the train extra the
# training code is never imported.
#   docker build -t superfusion .
#   docker run -p 8000:8000 superfusion
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1

WORKDIR /app
COPY pyproject.toml README.md constraints.txt ./
COPY runtime runtime
COPY postprocess postprocess
COPY datasets datasets
COPY evaluation evaluation
COPY export export
COPY service service
COPY jobs jobs
COPY cli cli
# `fast`: the compiled preprocessing kernels, compiled here once into a cache folder that the
# server's user owns (below), so that its processes only load them
ENV NUMBA_CACHE_DIR=/app/.numba-cache
# exact versions from the lock file (constraints.txt), the build backend included
RUN pip install -c constraints.txt pip && pip install -c constraints.txt --build-constraint constraints.txt ".[serve,openvino,fast]" && pip check && python -c "import sys, superfusion.service.main; assert 'torch' not in sys.modules" \
 && python -c "from superfusion.runtime import kernels; from superfusion.runtime.engine import warm_kernels; assert kernels.available(); warm_kernels()"

COPY models models
RUN useradd --create-home --uid 10001 superfusion && mkdir -p /app/.backend-cache && chown -R superfusion /app
USER superfusion
# `--backend auto` keeps its choice here; mount a volume on it to keep it across containers
ENV SUPERFUSION_CACHE_DIR=/app/.backend-cache

ENV SUPERFUSION_MODEL=/app/models/superfusion-long.onnx
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
  CMD python -c "import urllib.request, sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"
# without SUPERFUSION_API_TOKEN (or _TOKENS, _TOKENS_FILE) the image serves with auth OFF (and logs a warning saying so)
CMD ["sh", "-c", "superfusion serve --model \"$SUPERFUSION_MODEL\" --host 0.0.0.0 --port 8000 --workers ${WORKERS:-1} --threads ${THREADS:-2} $([ -z \"$SUPERFUSION_API_TOKEN$SUPERFUSION_API_TOKENS$SUPERFUSION_API_TOKENS_FILE\" ] && echo --allow-no-auth)"]
