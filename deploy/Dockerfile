# One image for the router and the services (docker-compose.yml picks the command), from pinned versions.
# BASE: an image with Python 3.11 whose `pip` and `python` are on PATH (default: the official python:3.11-slim;
# tests/pipeline/test_compose.py builds one from Debian packages instead: --build-arg BASE=localhost/tikf-base:bookworm).
ARG BASE=python:3.11-slim
FROM ${BASE}
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 NUMBA_CACHE_DIR=/var/cache/tikf/numba
WORKDIR /app
# the dependencies first, each at its pinned version (deploy/pin.py made the file): a layer that stays cached while
# only tikf's own code changes
COPY deploy/constraints.txt deploy/constraints.txt
RUN pip install -q -r deploy/constraints.txt
COPY deploy/tikf-writable /usr/local/bin/tikf-writable
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
# tikf itself, with the pinned build backend (no build isolation: nothing unpinned is fetched); /certs owned by tikf:
# a new named volume mounted there takes its owner, so the certs service can write it
RUN pip install -q --no-deps --no-build-isolation -c deploy/constraints.txt . \
    && useradd --create-home tikf && mkdir -p /out /certs "$NUMBA_CACHE_DIR" \
    && chown tikf /out /certs "$NUMBA_CACHE_DIR"
USER tikf
# the estimator's kernels compiled now, into numba's cache, instead of for ~13 s at each start (numba compiles
# again, once, on a CPU unlike the build machine's)
RUN python -c "from tikf.filters import warm_up; from tikf.model import load_model; warm_up('tikf', load_model(None))"
# and the offline evaluation's, for the sweep profile's Dask workers: each then loads the same code from the cache
RUN python -c "from tikf.sweep import warm_kernels; warm_kernels()"
ENTRYPOINT ["tikf"]
CMD ["--help"]
