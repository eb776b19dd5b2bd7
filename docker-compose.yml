# Scale-out recipe: Redis shared by two SurfR replicas behind nginx, and two job workers.
#   docker compose up --build -d        then   curl http://localhost:8080/readyz
# An id uploaded through the balancer can be meshed by either replica: both read Redis.
x-surfr: &surfr
  build: .
  image: surfr:latest
  environment:
    SURFR_REDIS_URL: redis://redis:6379/0
    SURFR_REDIS_TTL_S: "86400"
    SURFR_THREADS: "2"
    # Two slots: long jobs (heavy /sdf, meshes at 512, ensembles) may take one, so uploads and
    # ordinary meshes always have the other (SURFR_SHORT_JOB_SLOTS).
    SURFR_MAX_CONCURRENT_JOBS: "2"
    SURFR_QUEUE_TIMEOUT_S: "30"
    SURFR_MAX_UPLOAD_BYTES: "67108864"
    # X-Forwarded-For is honoured from the balancer alone (its fixed address below), so the
    # rate limits see each client's address and nobody else can choose one.
    SURFR_TRUSTED_PROXIES: "172.28.0.10"
    # The same secret on every replica: owner ids (HMACs of API keys) agree between them.
    SURFR_OWNER_SECRET: "${SURFR_OWNER_SECRET:-change-me}"
    # POST /v1/jobs: clouds and meshes in one folder that the replicas and workers share.
    SURFR_SPOOL_DIR: /srv/surfr/spool
  volumes:
    - spool:/srv/surfr/spool
  depends_on:
    redis:
      condition: service_healthy
  restart: unless-stopped

services:
  redis:
    image: redis:7-alpine
    # A cache, not a database: no persistence, and least-recently-used encodings are evicted
    # when memory runs out (their ids then answer 404 "upload again").
    command: ["redis-server", "--maxmemory", "2gb", "--maxmemory-policy", "allkeys-lru",
              "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api-1: *surfr
  api-2: *surfr

  # Jobs of POST /v1/jobs (RQ on the same Redis): each worker loads the model once and runs one
  # job at a time; `docker compose up --scale worker=N` for more.
  worker:
    <<: *surfr
    command: ["surfr", "worker"]
    healthcheck:
      disable: true
    deploy:
      replicas: 2

  lb:
    image: nginx:1.27-alpine
    ports:
      - "8080:80"
    networks:
      default:
        ipv4_address: 172.28.0.10
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      api-1:
        condition: service_healthy
      api-2:
        condition: service_healthy
    restart: unless-stopped

volumes:
  spool:

networks:
  default:
    ipam:
      config:
        - subnet: 172.28.0.0/24
