# A complete fe2dem deployment: a zenoh router, the job API (which hosts the macro server) and
# micro workers, sharing the RVE store volume.
#
#   export FE2DEM_ZENOH_PASSWORD=$(python -c "import secrets; print(secrets.token_hex(16))")
#   docker compose -f docker/compose.yaml up -d --scale worker=4
#   curl -H "Authorization: Bearer $FE2DEM_API_TOKEN" http://127.0.0.1:8000/health
#
# Every zenoh session authenticates with FE2DEM_ZENOH_USER / FE2DEM_ZENOH_PASSWORD (the
# router admits that user alone): a process without them cannot join as a worker.
# Workers on other machines: run the same image (or `pip install .`) there with the same two
# variables set and
#   fe2dem worker --connect tcp/<router host>:7447 --store <the same store, e.g. an NFS mount>
# The store must be one shared filesystem for all workers and the API.
name: fe2dem

x-image: &image
  image: fe2dem:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  environment:
    FE2DEM_ZENOH_USER: ${FE2DEM_ZENOH_USER:-fe2dem}
    FE2DEM_ZENOH_PASSWORD: ${FE2DEM_ZENOH_PASSWORD:?set FE2DEM_ZENOH_PASSWORD (the zenoh network's password)}

services:
  router:
    <<: *image
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
      interval: 10s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  api:
    <<: *image
    command: ["api", "--connect", "tcp/router:7447", "--store", "/store",
              "--host", "0.0.0.0", "--port", "8000", "--token-file", "/run/secrets/api_token"]
    secrets:
      - api_token
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - store:/store
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    <<: *image
    command: ["worker", "--connect", "tcp/router:7447", "--store", "/store",
              "--heartbeat-file", "/tmp/fe2dem-worker.alive"]
    volumes:
      - store:/store
    depends_on:
      router:
        condition: service_healthy
    # SIGTERM lets a worker finish its batch; leave it the time of one batch
    stop_grace_period: 60s
    # the serving loop touches the heartbeat file between batches (and every 0.2 s when idle);
    # a batch may take minutes, so only a loop silent for 15 min counts as hung
    healthcheck:
      test: ["CMD", "python", "-c", "import os, sys, time; sys.exit(time.time() - os.path.getmtime('/tmp/fe2dem-worker.alive') > 900)"]
      interval: 30s
      timeout: 3s
      retries: 3
    restart: unless-stopped

volumes:
  store:

secrets:
  api_token:
    file: ./api_token.secret   # create it: python -c "import secrets; print(secrets.token_urlsafe(32))" > docker/api_token.secret
