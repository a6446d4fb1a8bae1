# syntax=docker/dockerfile:1
# The helixlab service image: the API by default, a worker with `helixlab worker`, the schema
# with `helixlab migrate` (docker-compose.yml runs all three from it).
# Docker cannot run on the machines helixlab is developed on: this file has not been built
# there. tests/test_compose.py keeps it in step with docker-compose.yml and the settings.
# the web page's three.js comes from the npm registry, pinned by tools/web/package-lock.json
FROM node:20-slim AS web
WORKDIR /web
COPY tools/web/package.json tools/web/package-lock.json ./
RUN npm ci --no-audit --no-fund --loglevel=error

FROM python:3.11-slim

# HELIXLAB_DATA_DIR: nothing should land in the data folder once DATABASE_URL, REDIS_URL and
# HELIXLAB_BLOB_DIR are set, but it must be writable if something does (/app is root's)
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HELIXLAB_DATA_DIR=/data

WORKDIR /app

# the dependencies first, from pyproject.toml alone, so a change of the sources reuses them
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

# a plain install, as from a wheel: the packages, migrations/ and the web page with its built
# assets go into site-packages (setup.py keeps the vendor folder build.py made), and the
# sources are removed; nothing is imported from /app
COPY setup.py MANIFEST.in LICENSE /src/
COPY api /src/api
COPY pipeline /src/pipeline
COPY services /src/services
COPY migrations /src/migrations
COPY tools/web /src/tools/web
COPY --from=web /web/node_modules /src/tools/web/node_modules
RUN cp pyproject.toml README.md /src/ \
    && python /src/tools/web/build.py && rm -r /src/tools/web/node_modules \
    && pip install --no-deps /src && rm -r /src \
    && python -c "from services.storage.db import MIGRATIONS; assert (MIGRATIONS / 'versions').is_dir(), MIGRATIONS" \
    && helixlab --help > /dev/null

# a fixed uid, so the named volumes' files have one owner across rebuilds; the volume mount
# points exist here so that a new named volume takes their owner
RUN useradd --system --uid 10001 --no-create-home --home-dir /nonexistent helixlab \
    && mkdir -p /data /blobs \
    && chown helixlab:helixlab /data /blobs
USER helixlab

EXPOSE 8000
# slim has no curl; a 503 (degraded) raises in urlopen, and so does a refused connection
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=4)"]

CMD ["helixlab", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
