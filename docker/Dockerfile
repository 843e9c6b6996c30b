# posecast daemon image: the server with the compiled engine kernels, the built-in database
# (real motion capture from ReActIdle and ACCAD, in the package) and the viewer.
# Build from the repository root:  docker build -f docker/Dockerfile -t posecast .

# 1. The browser viewer: three.js from npm, copied into server/posecast/static.
FROM node:20-slim AS web
WORKDIR /src
COPY clients/web ./clients/web
COPY protocol ./protocol
RUN cd clients/web && npm ci --no-audit --no-fund && node build.mjs

# 2. The daemon.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY server ./server
COPY protocol ./protocol
COPY clients ./clients
COPY --from=web /src/server/posecast/static ./server/posecast/static
# The compiled kernels (the `fast` extra: numba) are what BENCHMARKS.md measures; the numpy
# backend is ~15x slower per character-tick. They are compiled here, at build time, into a
# cache the unprivileged user can read (and extend, should the run host's CPU differ).
RUN pip install --no-cache-dir '.[usd,fast,cluster]'
ENV NUMBA_CACHE_DIR=/var/cache/posecast/numba
RUN mkdir -p "$NUMBA_CACHE_DIR" \
 && python -c 'import posecast.engine.idle.kernels.compiled' \
 && python -c 'from posecast.engine.face.model import Face; Face(backend="numba")' \
 && chmod -R a+rwX /var/cache/posecast

# Inside a container the daemon must bind all interfaces; API keys are then required
# (POSECAST_API_KEYS='{"KEY": ["admin"]}').
ENV POSECAST_HOST=0.0.0.0 POSECAST_PORT=8765
# What survives a restart (characters, scene points, VMC targets, recordings, engine
# snapshots; README "Operations"): a volume, so that it outlives the container too.
ENV POSECAST_STATE_DIR=/var/lib/posecast/state
RUN mkdir -p "$POSECAST_STATE_DIR" && chown -R nobody /var/lib/posecast
VOLUME /var/lib/posecast
EXPOSE 8765 8766
USER nobody
ENTRYPOINT ["posecast"]
CMD ["serve", "--demo"]
