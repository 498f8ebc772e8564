# A whole orch cluster on one or more Docker hosts: a Ray head, N Ray workers, PostgreSQL (results) and
# MinIO (snapshots, S3 API). Everything is wired by environment variables, the same ones orch reads on a
# laptop. From the repository root:
#
#   docker compose -f docker/compose.yaml up -d --build --scale ray-worker=4
#   docker compose -f docker/compose.yaml exec ray-head orch submit configs/quickstart.yaml
#   docker compose -f docker/compose.yaml run --rm orch orch status quickstart
#
# tests/test_docker.py checks that these services, ports and variables match what the code reads.

x-orch-env: &orch-env
  ORCH_DB_URL: postgresql://orch:orch-password@postgres:5432/orch
  ORCH_STORE_URL: s3://orch-snapshots/store
  ORCH_S3_ENDPOINT_URL: http://s3:9000
  AWS_ACCESS_KEY_ID: orch
  AWS_SECRET_ACCESS_KEY: orch-secret-key
  AWS_DEFAULT_REGION: us-east-1
  ORCH_LOG_DIR: /work/orch-logs
  RAY_ADDRESS: ray-head:6379
  RAY_worker_niceness: "0"

x-orch-image: &orch-image
  image: orch:cpu
  build:
    context: ..
    dockerfile: docker/Dockerfile
  shm_size: 2gb   # Ray's object store lives in /dev/shm

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: orch
      POSTGRES_PASSWORD: orch-password
      POSTGRES_DB: orch
    ports: ["5432:5432"]
    volumes: [postgres-data:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "orch", "-d", "orch"]
      interval: 2s
      retries: 30

  s3:
    image: minio/minio
    command: server /data --address :9000 --console-address :9001
    environment:
      MINIO_ROOT_USER: orch
      MINIO_ROOT_PASSWORD: orch-secret-key
    ports: ["9000:9000", "9001:9001"]
    volumes: [s3-data:/data]
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      retries: 30

  s3-bucket:   # one-shot: creates the snapshot bucket
    image: minio/mc
    depends_on:
      s3: {condition: service_healthy}
    entrypoint: ["/bin/sh", "-c"]
    command: ["mc alias set local http://s3:9000 orch orch-secret-key && mc mb -p local/orch-snapshots"]

  db-upgrade:  # one-shot: creates or upgrades the results schema
    <<: *orch-image
    environment: *orch-env
    depends_on:
      postgres: {condition: service_healthy}
    command: ["orch", "db", "upgrade"]

  ray-head:
    <<: *orch-image
    environment: *orch-env
    depends_on:
      db-upgrade: {condition: service_completed_successfully}
      s3-bucket: {condition: service_completed_successfully}
    # the head schedules and runs the experiments' schedulers; its CPUs (HEAD_CPUS) also train
    command: ["ray", "start", "--head", "--port=6379", "--num-cpus=${HEAD_CPUS:-0}", "--dashboard-host=0.0.0.0", "--block"]
    ports: ["6379:6379", "8265:8265"]
    volumes: [../configs:/work/configs:ro]

  ray-worker:  # scale with --scale ray-worker=N; on other hosts run the same image with these variables
    <<: *orch-image
    environment: *orch-env
    depends_on: [ray-head]
    command: ["sh", "-c", "ray start --address=$$RAY_ADDRESS --num-cpus=${WORKER_CPUS:-4} --block"]
    deploy:
      replicas: 2

  orch:        # the command line, for `docker compose run --rm orch orch ...`
    <<: *orch-image
    environment: *orch-env
    depends_on: [ray-head]
    profiles: [cli]
    volumes: [../configs:/work/configs:ro]
    command: ["orch", "status"]

volumes:
  postgres-data:
  s3-data:
