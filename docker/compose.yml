# Single node: one daemon with the demo crowd.
#   POSECAST_API_KEYS='{"KEY": ["admin"]}' docker compose -f docker/compose.yml up
services:
  posecast:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8765:8765"   # HTTP API, control and stream sockets, viewer
      - "8766:8766"   # broadcast stream port (HTTP port + 1)
    environment:
      POSECAST_API_KEYS: ${POSECAST_API_KEYS:?set POSECAST_API_KEYS, e.g. {"KEY": ["admin"]}}
      POSECAST_TICK_RATE: "30"
    volumes:
      - posecast-state:/var/lib/posecast   # the state kept across restarts
    # A real database built from your motion capture, mounted read-only:
    #   - ./build/mocap.db:/data/mocap.db:ro
    # command: ["serve", "--demo", "--database", "/data/mocap.db"]
volumes:
  posecast-state:
