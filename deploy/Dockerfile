# One image for the router and the four services (docker-compose.yml picks the command).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 NUMBA_CACHE_DIR=/tmp/numba-cache
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
# /certs owned by tikf: a new named volume mounted there takes its owner, so the certs service can write it
RUN pip install . && useradd --create-home tikf && mkdir -p /out /certs && chown tikf /out /certs
USER tikf
ENTRYPOINT ["tikf"]
CMD ["--help"]
