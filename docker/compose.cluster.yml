# A cluster on NATS (README "Running a cluster"): nats-server with JetStream on a volume,
# two engine shards, two gateways, the built-in database (real motion capture).
#   POSECAST_API_KEYS='{"KEY": ["admin"]}' docker compose -f docker/compose.cluster.yml up
# Gateway 1: http://localhost:8765 (viewer, REST, sockets; broadcast stream on 8766),
# gateway 2: http://localhost:8775 (broadcast stream on 8776). Kill an engine
# (docker compose kill -s KILL engine-2): its characters resume on engine-1 within 3 s.
x-posecast: &posecast
  build:
    context: ..
    dockerfile: docker/Dockerfile
  depends_on:
    - nats
  restart: unless-stopped
  environment: &env
    POSECAST_API_KEYS: '${POSECAST_API_KEYS:?set POSECAST_API_KEYS, e.g. {"KEY": ["admin"]}}'
    POSECAST_TICK_RATE: "30"

services:
  nats:
    image: nats:2.10-alpine
    # JetStream keeps the character directory, the clock, the shards' heartbeats and
    # engine snapshots in /data; -m: the monitoring port (inside the network only)
    command: ["-js", "-sd", "/data", "-m", "8222"]
    volumes:
      - nats-data:/data
    restart: unless-stopped

  engine-1:
    <<: *posecast
    command: ["serve", "--nats", "nats://nats:4222", "--role", "engine", "--shard-id", "engine-1"]
  engine-2:
    <<: *posecast
    command: ["serve", "--nats", "nats://nats:4222", "--role", "engine", "--shard-id", "engine-2"]

  gateway-1:
    <<: *posecast
    command: ["serve", "--nats", "nats://nats:4222", "--role", "gateway", "--demo", "24"]
    ports:
      - "8765:8765"   # HTTP API, control and stream sockets, viewer
      - "8766:8766"   # broadcast stream port
  gateway-2:
    <<: *posecast
    # its own ports inside too: the hello message names the broadcast port clients use
    command: ["serve", "--nats", "nats://nats:4222", "--role", "gateway", "--port", "8775",
              "--stream-port", "8776"]
    ports:
      - "8775:8775"
      - "8776:8776"

volumes:
  nats-data:
