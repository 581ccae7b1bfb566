# posegraphd service image. Untested here: these machines have no Docker engine (see README).
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY backend backend
COPY api api
COPY frontends frontends
COPY posegraphd posegraphd
RUN python -m pip install --no-cache-dir --upgrade pip \
 && python -m pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
RUN useradd --create-home --uid 10001 posegraphd
COPY --from=build /wheels /wheels
RUN python -m pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels \
 && python -c "from backend.verification import kernels; kernels.warm_up()"  # numba's machine code, cached in the image
COPY datasets /app/datasets
ENV POSEGRAPHD_CATALOGUE=/app/datasets/catalogue.toml \
    POSEGRAPHD_DATA_DIR=/data
USER posegraphd
WORKDIR /home/posegraphd
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"
# Binding 0.0.0.0 requires a token: run with `-e POSEGRAPHD_TOKENS='["<secret>"]'` or mount a token file and
# add `--token-file /run/secrets/posegraphd`; without one, serve refuses to start.
ENTRYPOINT ["posegraphd", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
