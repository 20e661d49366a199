# drivecast under Docker Compose.
#
#   echo "DRIVECAST_TOKEN=$(openssl rand -hex 32)" > .env   # once: the server's token
#   docker-compose run --rm etl                  # the ETL on ./data/input -> ./data/store
#   docker-compose up -d serve                   # the champion over HTTP on 127.0.0.1:8000
#   docker-compose up -d scheduler               # retraining: nightly and on new tars
#
# Scale-out (profile dask; the same images and commands as `make cluster`, which is tested):
#   docker-compose --profile dask up -d --scale dask-worker=4 dask-scheduler dask-worker
#   docker-compose --profile dask run --rm etl-dask      # the ETL on that cluster
# Object storage (profile s3): a MinIO server and its bucket `drivecast`; the store at
# s3://drivecast/store, every service reading AWS_ENDPOINT_URL and the keys from x-s3-env:
#   docker-compose --profile s3 up -d minio minio-bucket
#   docker-compose --profile dask --profile s3 run --rm etl-dask-s3
#
# UNTESTED: these machines have no Docker engine, so no service here has ever run; a test
# validates the file with `docker-compose config`. The dask and S3 paths are tested without
# Docker (a real scheduler, workers and moto_server as processes: tests/pipelines/test_dask_runner.py,
# tests/feature_store/test_s3_store.py). The Flink profile is UNTESTED and unsupported: Beam's
# Flink job server fetches a jar from a repository these machines cannot reach.
#   docker-compose --profile flink up -d jobmanager taskmanager beam-worker jobserver
#   docker-compose --profile flink run --rm etl-flink   # the same pipeline on the Flink cluster
#
# The Flink path: etl-flink submits the Beam pipeline to Beam's Flink job server, which runs it
# on the jobmanager/taskmanager cluster; the task manager hands the Python stages to the SDK
# worker pool `beam-worker` (our image, sharing the task manager's network, hence
# localhost:50000), which reads and writes ./data like the local etl does. Use
# --environment_type=DOCKER instead only where task managers can start containers themselves.

x-drivecast: &drivecast
  build: .
  image: drivecast:latest
  volumes:
    - ./data:/data

# The standard AWS variables (as boto3 reads them) for a store on the MinIO service.
x-s3-env: &s3-env
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: drivecast
  AWS_SECRET_ACCESS_KEY: drivecast-secret
  AWS_REGION: us-east-1

services:
  etl:
    <<: *drivecast
    command: ["drivecast", "etl", "--input", "/data/input", "--store", "/data/store"]

  # Every request but /healthz carries the token (Authorization: Bearer $DRIVECAST_TOKEN, or
  # the token as the password a browser asks for); Compose refuses to start without one (.env,
  # above). Published on the host's loopback only: to serve other machines, publish
  # "8000:8000" and add "--allowed-hosts", "<the name they use>" to the command.
  serve:
    <<: *drivecast
    command: ["drivecast", "serve", "--store", "/data/store", "--models", "/data/models",
              "--model", "champion", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      DRIVECAST_TOKEN: ${DRIVECAST_TOKEN:?set DRIVECAST_TOKEN in .env, the token serve requires}
    ports:
      - "127.0.0.1:8000:8000"
    restart: unless-stopped
    healthcheck:
      # ready = a model is loaded (503 before the first promotion)
      test: ["CMD", "python", "-c",
             "import os, urllib.request as u; u.urlopen(u.Request('http://127.0.0.1:8000/readyz',
             headers={'Authorization': 'Bearer ' + os.environ['DRIVECAST_TOKEN']}))"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s

  # Retraining: a cycle at 03:00 UTC and whenever new tars appear in ./data/input (checked
  # every 5 minutes); promotions move the champion alias that `serve` follows.
  scheduler:
    <<: *drivecast
    command: ["drivecast", "schedule", "--input", "/data/input", "--store", "/data/store",
              "--models", "/data/models", "--cron", "0 3 * * *", "--on-new-data",
              "--poll", "300"]
    restart: unless-stopped
    stop_signal: SIGTERM
    stop_grace_period: 10m  # SIGTERM ends the running cycle at its next step

  etl-flink:
    <<: *drivecast
    profiles: ["flink"]
    depends_on: [jobserver, beam-worker]
    command:
      - drivecast
      - etl
      - --input
      - /data/input
      - --store
      - /data/store
      - --runner=PortableRunner
      - --job_endpoint=jobserver:8099
      - --artifact_endpoint=jobserver:8098
      - --environment_type=EXTERNAL
      - --environment_config=localhost:50000

  jobmanager:
    image: flink:1.19
    profiles: ["flink"]
    command: jobmanager
    ports:
      - "8081:8081"  # Flink web UI
    environment:
      FLINK_PROPERTIES: |
        jobmanager.rpc.address: jobmanager

  taskmanager:
    image: flink:1.19
    profiles: ["flink"]
    command: taskmanager
    depends_on: [jobmanager]
    volumes:
      - beam-artifacts:/tmp/beam-artifact-staging
    environment:
      FLINK_PROPERTIES: |
        jobmanager.rpc.address: jobmanager
        taskmanager.numberOfTaskSlots: 2

  beam-worker:
    <<: *drivecast
    profiles: ["flink"]
    network_mode: "service:taskmanager"
    depends_on: [taskmanager]
    command: ["python", "-m", "apache_beam.runners.worker.worker_pool_main",
              "--service_port=50000"]

  jobserver:
    image: apache/beam_flink1.19_job_server:2.78.0
    profiles: ["flink"]
    depends_on: [jobmanager]
    command:
      - --flink-master=jobmanager:8081
      - --job-host=0.0.0.0
      - --artifacts-dir=/tmp/beam-artifact-staging
    volumes:
      - beam-artifacts:/tmp/beam-artifact-staging

  dask-scheduler:
    <<: *drivecast
    profiles: ["dask"]
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786",
              "--dashboard-address", ":8787"]
    ports:
      - "8786:8786"  # the address --dask-address names
      - "8787:8787"  # the dashboard (bokeh)

  dask-worker:
    <<: *drivecast
    profiles: ["dask"]
    depends_on: [dask-scheduler]
    # One thread per worker (a unit is CPU-bound Python); no nanny, as make cluster.
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1", "--no-nanny"]
    environment:
      <<: *s3-env
      DASK_LOGGING__DRIVECAST: info

  etl-dask:
    <<: *drivecast
    profiles: ["dask"]
    depends_on: [dask-scheduler, dask-worker]
    command: ["drivecast", "etl", "--input", "/data/input", "--store", "/data/store",
              "--runner", "dask", "--dask-address", "tcp://dask-scheduler:8786"]

  etl-dask-s3:
    <<: *drivecast
    profiles: ["dask", "s3"]
    depends_on: [dask-scheduler, dask-worker, minio-bucket]
    environment: *s3-env
    command: ["drivecast", "etl", "--input", "/data/input", "--store", "s3://drivecast/store",
              "--runner", "dask", "--dask-address", "tcp://dask-scheduler:8786"]

  minio:
    image: minio/minio:RELEASE.2025-09-07T16-13-09Z
    profiles: ["s3"]
    command: ["server", "/export", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: drivecast
      MINIO_ROOT_PASSWORD: drivecast-secret
    ports:
      - "9000:9000"  # S3 API: AWS_ENDPOINT_URL=http://localhost:9000 from the host
      - "9001:9001"  # console
    volumes:
      - minio-data:/export

  minio-bucket:
    image: minio/mc:RELEASE.2025-08-13T08-35-41Z
    profiles: ["s3"]
    depends_on: [minio]
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        until mc alias set local http://minio:9000 drivecast drivecast-secret; do sleep 1; done
        && mc mb --ignore-existing local/drivecast

volumes:
  beam-artifacts:
  minio-data:
